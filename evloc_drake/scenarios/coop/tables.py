"""Results of a coop run and their tables: Table 11.1 (per robot P_x, 3sigma area, messages), the
comparison with the reference variant, and the R_A,lim sweep table of Fig. 11.9."""
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from evloc_drake.analysis import metrics
from evloc_drake.scenarios.coop.config import CoopScenario


@dataclass
class CoopResult:
    label: str
    scenario: CoopScenario
    t: np.ndarray                       # (K,)
    est: np.ndarray                     # (K, N, 3)
    P: np.ndarray                       # (K, N, 3, 3)
    truth: np.ndarray                   # (K, N, 3)
    advanced: np.ndarray                # (N,) bool
    detection_range: np.ndarray         # (N,)
    sent: np.ndarray                    # (N,)
    received: np.ndarray                # (N,)
    bytes_sent: np.ndarray              # (N,)
    lost: int
    lost_by_reason: Dict[str, int]
    stats: Dict[str, np.ndarray]        # STAT_FIELDS -> (N,)
    contacts: np.ndarray                # (N,) wall contacts
    wall_time: float
    steps: int
    entries: Optional[np.ndarray] = None  # (M, 6): t, robot, rx(1)/tx(0), peer, kind, nbytes

    @property
    def N(self) -> int:
        return int(self.est.shape[1])

    @property
    def messages(self) -> np.ndarray:
        """Per robot, sent + received (thesis count)."""
        return self.sent + self.received

    @property
    def total_messages(self) -> int:
        return int(self.messages.sum())

    @property
    def limited(self) -> np.ndarray:
        return ~self.advanced

    def Px_mean(self) -> np.ndarray:
        return self.P[:, :, 0, 0].mean(axis=0)

    def Py_mean(self) -> np.ndarray:
        return self.P[:, :, 1, 1].mean(axis=0)

    def area(self) -> np.ndarray:
        """3sigma ellipse area 9 pi sqrt(det P_xy), (K, N)."""
        P = self.P
        det = P[:, :, 0, 0] * P[:, :, 1, 1] - P[:, :, 0, 1] * P[:, :, 1, 0]
        return 9.0 * math.pi * np.sqrt(np.maximum(det, 0.0))

    def area_mean(self) -> np.ndarray:
        return self.area().mean(axis=0)

    def position_rmse(self) -> np.ndarray:
        e = np.hypot(self.est[..., 0] - self.truth[..., 0], self.est[..., 1] - self.truth[..., 1])
        return np.sqrt(np.mean(e * e, axis=0))

    def nees(self) -> np.ndarray:
        """Mean 2-D position NEES per robot (2 for a consistent filter; nan for G_RA)."""
        e = self.est[..., :2] - self.truth[..., :2]
        P = self.P
        det = P[:, :, 0, 0] * P[:, :, 1, 1] - P[:, :, 0, 1] ** 2
        q = (P[:, :, 1, 1] * e[..., 0] ** 2 - 2 * P[:, :, 0, 1] * e[..., 0] * e[..., 1]
             + P[:, :, 0, 0] * e[..., 1] ** 2)
        out = np.full(self.N, np.nan)
        for i in range(self.N):
            ok = det[:, i] > 1e-12
            if ok.any():
                out[i] = float(np.mean(q[ok, i] / det[ok, i]))
        return out

    def trace_xy(self) -> np.ndarray:
        """trace(P_xy) per sample and robot, (K, N) [m^2]."""
        return self.P[:, :, 0, 0] + self.P[:, :, 1, 1]

    def quarter_trace(self, reduce=np.mean) -> np.ndarray:
        """``reduce`` (mean, max, min) of trace(P_xy) over each quarter of the run, (4, N) [m^2]."""
        tr = self.trace_xy()
        K = len(self.t)
        return np.array([reduce(tr[q * K // 4:(q + 1) * K // 4], axis=0) for q in range(4)])

    def quarter_means(self) -> np.ndarray:
        """Mean of trace(P_xy) over each quarter of the run, (4, N) [m^2]."""
        return self.quarter_trace(np.mean)

    def quarter_ratio(self) -> np.ndarray:
        """Mean of trace(P_xy) over the last quarter / over the second quarter, per robot (nan for G_RA)."""
        qm = self.quarter_means()
        q2, q4 = qm[1], qm[3]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(q2 > 0, q4 / q2, np.nan)
        r[self.advanced] = np.nan
        return r

    def group(self) -> dict:
        """Table 11.1 group row: averages over G_RL, message total over all robots; plus TP_y (Fig. 11.9)."""
        L = self.limited
        return dict(Px=float(self.Px_mean()[L].mean()), area=float(self.area_mean()[L].mean()),
                    messages=self.total_messages, TPy=float(self.Py_mean()[L].mean()),
                    bytes=int(self.bytes_sent.sum()), rmse=float(np.sqrt(np.mean(self.position_rmse()[L] ** 2))),
                    nees=float(np.nanmean(self.nees()[L])), max_quarter_ratio=float(np.nanmax(self.quarter_ratio())),
                    refused=int(self.stats["validator_refused"].sum() + self.stats["sensor_refused"].sum()
                                + self.stats.get("refused_factor", np.zeros(1)).sum()))

    def summary(self) -> dict:
        """JSON-able summary (per robot and group)."""
        return dict(label=self.label, duration=self.scenario.duration, wall_time=self.wall_time,
                    steps=self.steps, group=self.group(),
                    robots=[dict(robot=i + 1, advanced=bool(self.advanced[i]), Px=float(self.Px_mean()[i]),
                                 area=float(self.area_mean()[i]), messages=int(self.messages[i]),
                                 sent=int(self.sent[i]), received=int(self.received[i]),
                                 bytes_sent=int(self.bytes_sent[i]), rmse=float(self.position_rmse()[i]),
                                 nees=float(self.nees()[i]), quarter_ratio=float(self.quarter_ratio()[i]),
                                 updates=int(self.stats["updates"][i]), contacts=int(self.contacts[i]),
                                 **{k: int(v[i]) for k, v in self.stats.items() if k.startswith("refused")
                                    or k in ("sensor_refused", "validator_refused", "timeouts")})
                            for i in range(self.N)],
                    lost=self.lost, lost_by_reason=self.lost_by_reason)


def format_coop_table(result, others: Sequence = ()) -> str:
    """Table 11.1 layout: per robot time-averaged P_x, 3sigma area, messages; the G_R row (averages over
    the limited robots, message total over all).  ``result`` may be one CoopResult or a list; the
    variants are printed side by side (four per block)."""
    results = list(result) if isinstance(result, (list, tuple)) else [result]
    results += list(others)
    blocks = []
    for b0 in range(0, len(results), 4):
        rs = results[b0:b0 + 4]
        w = 30
        head = f"{'R_i':>5} " + "".join(f"{r.label[:w]:^{w}}" for r in rs)
        sub = f"{'':>5} " + "".join(f"{'P_x':>9}{'A_ellip':>10}{'Msgs':>9}  " for _ in rs)
        lines = [head, sub, "-" * len(sub)]
        N = rs[0].N
        for i in range(N):
            row = f"{i + 1:>4}{'*' if rs[0].advanced[i] else ' '} "
            for r in rs:
                row += f"{r.Px_mean()[i]:9.4f}{r.area_mean()[i]:10.4f}{int(r.messages[i]):9d}  "
            lines.append(row)
        row = f"{'G_R':>5} "
        for r in rs:
            g = r.group()
            row += f"{g['Px']:9.4f}{g['area']:10.4f}{g['messages']:9d}  "
        lines += ["-" * len(sub), row]
        blocks.append("\n".join(lines))
    note = "(* = advanced robot G_RA; P_x in m^2, A_ellip = 9 pi sqrt(det P_xy) in m^2; G_R row: P_x and " \
           "A_ellip averaged over the limited robots, messages (sent + received) summed over all)"
    return "\n\n".join(blocks) + "\n" + note


def compare_lines(results, reference: str) -> List[str]:
    """Messages and covariance of each variant relative to the reference, and the boundedness check."""
    ref = next((r for r in results if r.label == reference), None)
    lines = []
    for r in results:
        g = r.group()
        s = (f"{r.label}: T.M. = {g['messages']}, group P_x = {g['Px']:.4f}, TP_y = {g['TPy']:.4f}, "
             f"RMSE = {g['rmse']:.3f} m, NEES = {g['nees']:.2f}, max last/second-quarter = "
             f"{g['max_quarter_ratio']:.2f}, refused = {g['refused']}, {r.wall_time:.1f} s wall")
        if ref is not None and r is not ref:
            gr = ref.group()
            s += (f"; vs {reference}: messages {100.0 * g['messages'] / max(gr['messages'], 1):.2f} %, "
                  f"P_x x{g['Px'] / gr['Px']:.2f}")
        lines.append(s)
    return lines


def ensemble_quarter_ratio(quarter_means) -> np.ndarray:
    """Per robot, E[mean trace P_xy over the last quarter] / E[... over the second quarter], E over runs
    (seeds) of one configuration; ``quarter_means`` is a list of (4, N) arrays (:meth:`CoopResult.
    quarter_means`).  A covariance that diverges grows in expectation; one that is bounded by recurring
    encounters has a stationary expectation, whatever the length of one run's longest gap."""
    qm = np.asarray(quarter_means, dtype=float)        # (runs, 4, N)
    return qm[:, 3].mean(axis=0) / qm[:, 1].mean(axis=0)


def sweep_table(param, values, seeds, rows) -> dict:
    """The Fig. 11.9 sweep: per value, mean and sd over seeds of TP_y and of the total messages, the worst
    single-run and the ensemble last/second-quarter ratios, mean NEES; monotonicity and Spearman rho."""
    col = metrics.column
    table = metrics.sweep_table(param, values, rows, [
        ("cov_mean", "TP_y m^2", "9.4f", col("TPy")), ("cov_std", "sd", "7.4f", col("TPy", np.std)),
        ("msgs_mean", "T.M.", "9.0f", col("messages")), ("msgs_std", "sd", "8.0f", col("messages", np.std)),
        ("max_quarter_ratio", "max q4/q2", "9.2f", col("max_quarter_ratio", np.max)),
        ("ensemble_quarter_ratio", "E q4/E q2", "9.2f",
         lambda runs: ensemble_quarter_ratio([r["quarter_means"] for r in runs]).max()),
        ("nees_mean", "NEES", "6.2f", col("nees"))])
    mm, cm = table["msgs_mean"], table["cov_mean"]
    mono_m = bool(np.all(np.diff(mm) <= 0))
    mono_c = bool(np.all(np.diff(cm) >= 0))
    table["text"] += (f"\nmessages fall monotonically with {param}: {mono_m}; covariance rises monotonically: "
                      f"{mono_c}; Spearman (value, T.M.) = {metrics.spearman_rho(values, mm):.3f}, (value, TP_y) = "
                      f"{metrics.spearman_rho(values, cm):.3f}")
    table.update(param=param, seeds=seeds, monotone_messages=mono_m, monotone_covariance=mono_c, rows=rows)
    return table
