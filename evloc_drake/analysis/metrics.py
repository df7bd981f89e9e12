"""Accuracy and bandwidth metrics of a localization run (numpy only).

The thesis scores runs by the IAE of x and y against the camera and by an "error %" whose unit is
the IAE that a 1 % enlargement of the trajectory would produce (Table 9.3, L14152-14171).
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np


def iae(t, err):
    """Integral of absolute error, trapezoidal over sample times t (units: error unit x seconds)."""
    t = np.asarray(t, float)
    e = np.abs(np.asarray(err, float))
    if t.size < 2:
        return 0.0
    return float(np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(t)))


def scaling_iae(t, p_true, scale=0.01, origin=(0.0, 0.0)):
    """IAE in x and y of a trajectory enlarged by ``scale`` about ``origin`` (Table 9.3's 1 % unit).

    Enlarging p by 1 % about the world origin moves each sample by 0.01 |p - origin| per axis, so
    the unit is 0.01 * integral |x - x0| dt (and the same for y).
    """
    p = np.asarray(p_true, float)
    return (scale * iae(t, p[:, 0] - origin[0]), scale * iae(t, p[:, 1] - origin[1]))


def error_percent(t, p_true, p_est, origin=(0.0, 0.0)):
    """Thesis error % per axis and their mean: IAE / IAE of a 1 % scaling (L14170-14171)."""
    p_true = np.asarray(p_true, float)
    p_est = np.asarray(p_est, float)
    ux, uy = scaling_iae(t, p_true, origin=origin)
    ex = iae(t, p_est[:, 0] - p_true[:, 0])
    ey = iae(t, p_est[:, 1] - p_true[:, 1])
    px = ex / ux if ux > 0 else float("nan")
    py = ey / uy if uy > 0 else float("nan")
    return px, py, 0.5 * (px + py)


def position_errors(p_true, p_est):
    """Euclidean position error per sample."""
    d = np.asarray(p_est, float)[:, :2] - np.asarray(p_true, float)[:, :2]
    return np.hypot(d[:, 0], d[:, 1])


def rmse(errors):
    e = np.asarray(errors, float)
    return float(np.sqrt(np.mean(e * e))) if e.size else float("nan")


def nees(err, P):
    """Normalised estimation error squared e^T P^-1 e per sample; err (N, n), P (N, n, n).

    Samples whose P is singular (e.g. a robot with an exact global pose) give NaN.
    """
    err = np.asarray(err, float)
    P = np.asarray(P, float)
    out = np.full(err.shape[0], np.nan)
    for i in range(err.shape[0]):
        try:
            out[i] = float(err[i] @ np.linalg.solve(P[i], err[i]))
        except np.linalg.LinAlgError:
            pass
    return out


#: two-sided 95 % interval of a chi-square variable with 2 degrees of freedom (2-D position NEES):
#: [-2 ln 0.975, -2 ln 0.025]
NEES_BAND_95_2D = (-2.0 * np.log(0.975), -2.0 * np.log(0.025))


def nees_in_band(values, band=NEES_BAND_95_2D) -> float:
    """Fraction of the finite per-step NEES values inside ``band`` (0.95 for a consistent filter)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return float("nan")
    return float(np.mean((v >= band[0]) & (v <= band[1])))


def wrap_angle(a):
    return (np.asarray(a, float) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass
class RunMetrics:
    """One row of a Table 9.3-style result table."""

    label: str
    iae_x: float
    iae_y: float
    iae_xy: float
    error_pct: float
    rmse: float
    max_error: float
    mean_nees: float
    global_queries: int
    link_bytes: int
    improvement_pct: float = float("nan")
    nees_in_band: float = float("nan")     # fraction of steps with the 2-D NEES in its chi2 95 % band
    request_held_s: float = float("nan")   # s a request gate (GPS satellites, abrupt motion) held a request

    def as_dict(self):
        return asdict(self)


def run_metrics(label, t, p_true, p_est, P_pose=None, global_queries=0, link_bytes=0,
                origin=(0.0, 0.0)):
    """Compute every metric of a run from logged true and estimated poses.

    ``P_pose`` (N, 3, 3) enables NEES over (x, y). Error % uses the 1 % scaling about ``origin``.
    """
    p_true = np.asarray(p_true, float)
    p_est = np.asarray(p_est, float)
    ex = iae(t, p_est[:, 0] - p_true[:, 0])
    ey = iae(t, p_est[:, 1] - p_true[:, 1])
    _, _, pct = error_percent(t, p_true, p_est, origin=origin)
    e = position_errors(p_true, p_est)
    mean_nees = in_band = float("nan")
    if P_pose is not None:
        P_pose = np.asarray(P_pose, float)
        vals = nees(p_est[:, :2] - p_true[:, :2], P_pose[:, :2, :2])
        if np.any(np.isfinite(vals)):
            mean_nees = float(np.nanmean(vals))
            in_band = nees_in_band(vals)
    return RunMetrics(label, ex, ey, 0.5 * (ex + ey), pct, rmse(e), float(np.max(e)) if e.size else 0.0,
                      mean_nees, int(global_queries), int(link_bytes), nees_in_band=in_band)


def add_improvement(rows, reference_label):
    """Improvement % vs a reference row: mean over x, y of IAE_ref / IAE_row x 100 (Table 9.3)."""
    ref = next((r for r in rows if r.label == reference_label), None)
    if ref is None:
        return rows
    for r in rows:
        if r is ref:
            continue
        if r.iae_x > 0 and r.iae_y > 0:
            r.improvement_pct = 100.0 * 0.5 * (ref.iae_x / r.iae_x + ref.iae_y / r.iae_y)
    return rows


def lap_mean_errors(t, p_true, errors, lap_period):
    """Mean error per lap of duration ``lap_period`` (used for the boundedness check)."""
    t = np.asarray(t, float)
    e = np.asarray(errors, float)
    laps = np.floor((t - t[0]) / lap_period).astype(int)
    n = laps.max() + 1 if laps.size else 0
    return np.array([e[laps == k].mean() for k in range(n) if np.any(laps == k)])


def spearman_rho(a, b):
    """Spearman rank correlation (average ranks for ties), no scipy needed."""
    def ranks(v):
        v = np.asarray(v, float)
        order = np.argsort(v, kind="mergesort")
        r = np.empty(v.size)
        r[order] = np.arange(v.size, dtype=float)
        for val in np.unique(v):
            idx = v == val
            if idx.sum() > 1:
                r[idx] = r[idx].mean()
        return r
    ra, rb = ranks(a), ranks(b)
    ra -= ra.mean()
    rb -= rb.mean()
    den = np.sqrt(np.sum(ra * ra) * np.sum(rb * rb))
    return float(np.sum(ra * rb) / den) if den > 0 else float("nan")


def sweep_table(param, values, rows, columns, value_width=14) -> dict:
    """The table of a parameter sweep: one line per swept value, one column per statistic.

    ``rows``: one dict per run, with the swept value under ``"value"``.  ``columns``: ``(key, head, fmt,
    stat)`` with ``stat(runs) -> float`` over the runs of one value (:func:`column` builds the usual
    mean / sd / max of one field).  Returns ``{"values": [...], key: [one per value], ..., "text": str}``.
    """
    by = {}
    for r in rows:
        by.setdefault(float(r["value"]), []).append(r)
    out = {"values": [float(v) for v in values]}
    out.update({key: [] for key, _, _, _ in columns})
    head = f"{param:>{value_width}}" + "".join(f"  {h:>{int(fmt.split('.')[0])}}" for _, h, fmt, _ in columns)
    lines = [head, "-" * len(head)]
    for v in values:
        runs = by[float(v)]
        line = f"{v:>{value_width}g}"
        for key, _, fmt, stat in columns:
            x = float(stat(runs))
            out[key].append(x)
            line += f"  {x:{fmt}}"
        lines.append(line)
    out["text"] = "\n".join(lines)
    return out


def column(field, reduce=np.mean):
    """A :func:`sweep_table` statistic: ``reduce`` (mean, std, max ...) of ``field`` over the runs."""
    return lambda runs: reduce(np.array([r[field] for r in runs], dtype=float))


def format_table(rows, columns=None):
    """Plain-text table of RunMetrics rows, Table 9.3 layout first."""
    columns = columns or ["label", "iae_x", "iae_y", "iae_xy", "error_pct", "improvement_pct", "rmse",
                          "max_error", "mean_nees", "nees_in_band", "global_queries", "link_bytes"]
    heads = {"label": "method", "iae_x": "IAE x [m s]", "iae_y": "IAE y [m s]", "iae_xy": "IAE xy",
             "error_pct": "error %", "improvement_pct": "improv. %", "rmse": "RMSE [m]",
             "max_error": "max [m]", "mean_nees": "NEES xy", "nees_in_band": "in 95% band",
             "global_queries": "queries",
             "link_bytes": "bytes"}

    def fmt(v):
        if isinstance(v, str):
            return v
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if not np.isfinite(v):
            return "-"
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.3e}"

    cells = [[heads.get(c, c) for c in columns]]
    for r in rows:
        d = r.as_dict() if hasattr(r, "as_dict") else dict(r)
        cells.append([fmt(d.get(c, float("nan"))) for c in columns])
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    lines = []
    for j, row in enumerate(cells):
        lines.append("  ".join(s.ljust(w) if i == 0 else s.rjust(w) for i, (s, w) in enumerate(zip(row, widths))))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def json_text(obj) -> str:
    """Strict JSON of ``obj`` (dicts, lists, numbers, numpy scalars): NaN and infinities become ``null``
    (Python's ``json`` would write bare ``NaN``, which other readers refuse)."""
    import json
    import math

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, (float, np.floating)):
            return float(v) if math.isfinite(v) else None
        if isinstance(v, np.integer):
            return int(v)
        return v
    return json.dumps(clean(obj), indent=1, allow_nan=False)
