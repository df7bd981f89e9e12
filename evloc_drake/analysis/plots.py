"""Matplotlib figures of runs and sweeps, written as PNG files (Agg backend, no screen needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from evloc_drake.analysis import metrics  # noqa: E402


def _ellipse(ax, mean, P_xy, n_sigma=3.0, **kw):
    vals, vecs = np.linalg.eigh(0.5 * (P_xy + P_xy.T))
    vals = np.clip(vals, 0.0, None)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    ax.add_patch(Ellipse(mean, 2 * n_sigma * np.sqrt(vals[1]), 2 * n_sigma * np.sqrt(vals[0]), angle=angle,
                         fill=False, **kw))


def trajectory(results, path, n_ellipses=40, max_time=None):
    """Top view: true and estimated paths, 3-sigma ellipses, global-correction markers."""
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 5), squeeze=False)
    for ax, r in zip(axes[0], results):
        sel = slice(None) if max_time is None else r.t <= max_time
        ax.plot(r.truth[sel, 0], r.truth[sel, 1], color="0.3", lw=0.8, label="true")
        ax.plot(r.estimate[sel, 0], r.estimate[sel, 1], color="tab:blue", lw=0.8, label="estimate")
        idx = np.linspace(0, len(r.t[sel]) - 1, n_ellipses).astype(int) if len(r.t[sel]) else []
        for i in idx:
            _ellipse(ax, r.estimate[i, :2], r.pose_cov[i, :2, :2], color="tab:orange", lw=0.6)
        ev = r.event_times()
        if max_time is not None:
            ev = ev[ev <= max_time]
        if len(ev):
            j = np.searchsorted(r.t, ev)
            j = j[j < len(r.t)]
            ax.plot(r.estimate[j, 0], r.estimate[j, 1], "r.", ms=4, label=f"global corrections ({len(ev)})")
        ax.set_title(r.label)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def ra_over_time(results, path, ra_lim=None, max_time=None):
    """R_A (6.7) against time with the limit and the correction instants."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for r in results:
        sel = slice(None) if max_time is None else r.t <= max_time
        ra = np.where(r.ra[sel] > 0, r.ra[sel], np.nan)     # log axis: R_A = 0 (exact pose) not drawn
        ax.plot(r.t[sel], ra, lw=0.8, label=r.label)
    if ra_lim is not None:
        ax.axhline(ra_lim, color="k", ls="--", lw=0.8, label="R_A,lim")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("R_A")
    ax.set_yscale("log")              # R_A > 0: a log axis (symlog drew negative ticks)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def error_over_time(results, path):
    """Position error of each run against time."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for r in results:
        ax.plot(r.t, metrics.position_errors(r.truth[:, :3], r.estimate[:, :3]), lw=0.8, label=r.label)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [m]")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def sweep(values, error_pct, queries, path, param="trigger.ra_lim", error_std=None, query_std=None):
    """The bandwidth/accuracy trade-off (Fig. 9.11): error % and global queries against the parameter."""
    fig, ax1 = plt.subplots(figsize=(7, 4))
    ax1.errorbar(values, error_pct, yerr=error_std, color="tab:blue", marker="o", capsize=3, label="error %")
    ax1.set_xscale("log")
    ax1.set_xlabel(param)
    ax1.set_ylabel("error %", color="tab:blue")
    ax2 = ax1.twinx()
    ax2.errorbar(values, queries, yerr=query_std, color="tab:red", marker="s", capsize=3, label="queries")
    ax2.set_ylabel("global queries", color="tab:red")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
