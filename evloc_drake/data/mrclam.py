"""UTIAS MRCLAM data set: loader and odometry.

Data: Leung, Halpern, Barfoot, Liu, "The UTIAS multi-robot cooperative localization and mapping
dataset", IJRR 30(8), 2011 (http://asrl.utias.utoronto.ca/datasets/mrclam/).  Nothing is copied into
the repository; :func:`load_mrclam` takes the path of an ``MRCLAM_DatasetN`` directory, and
:func:`find_data_dir` locates ``shared/data`` through ``$EVLOC_DATA`` or by walking up from the
current directory and from this package.

Files: ``RobotN_Odometry.dat`` (t, v, w commands, ~67 Hz), ``RobotN_Measurement.dat`` (t, barcode,
range, bearing; camera), ``RobotN_Groundtruth.dat`` (t, x, y, theta; Vicon), ``Barcodes.dat``
(subject -> barcode; subjects 1-5 are the robots), ``Landmark_Groundtruth.dat``.

Bad input: a line that is not numbers (wrong column count, non-ASCII digits such as ``"١"``, ``1_000``,
NaN/inf) or that is physically implausible (an odometry speed or turn rate beyond the robot's limits,
a ground-truth pose outside :data:`MAX_COORDINATE`) is dropped and counted in
``MrclamDataset.bad_lines`` as ``"<file>:<reason>"``.  A file that is not text (not UTF-8) or that keeps
fewer than two valid rows raises :class:`MrclamFormatError`, naming the file and, where there is one,
the line.

Odometry: the command logged at t_i is in force on [t_i, t_{i+1}) and each constant piece is an exact
arc (:func:`integrate_odometry`).  :func:`dead_reckoning_rmse` gives odometry alone (dataset 6: 2.73 m
pooled over robots 2-5, 2.58 m mean of the per-robot RMSEs).  The replay of the cooperative methods is
:mod:`evloc_drake.estimation.mrclam_replay`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from evloc_drake.models import relative as rel
from evloc_drake.validation import DataError

ROBOT_IDS = (1, 2, 3, 4, 5)
#: iRobot Create: 0.34 m diameter disc.  A_Ri for the area event (6.7).
CREATE_AREA = math.pi * 0.17**2


# ---------------------------------------------------------------------------------------------------
# locating and loading
# ---------------------------------------------------------------------------------------------------

def find_data_dir(sub: str = "mrclam/MRCLAM_Dataset6") -> Optional[Path]:
    """``$EVLOC_DATA/sub`` if set, else the first ``shared/data/sub`` found walking up from the cwd
    and from this file.  None when absent."""
    env = os.environ.get("EVLOC_DATA")
    if env:
        p = Path(env) / sub
        return p if p.is_dir() else None
    for start in (Path.cwd(), Path(__file__).resolve()):
        for d in [start, *start.parents]:
            p = d / "shared" / "data" / sub
            if p.is_dir():
                return p
    return None


@dataclass
class RobotLog:
    odometry: np.ndarray      # (n, 3) t, v, w
    measurements: np.ndarray  # (m, 4) t, subject, range, bearing
    groundtruth: np.ndarray   # (g, 4) t, x, y, theta


@dataclass
class MrclamDataset:
    path: Path
    robots: Dict[int, RobotLog]
    landmarks: np.ndarray          # (L, 5) subject, x, y, sd_x, sd_y
    barcodes: Dict[int, int]       # subject -> barcode
    bad_lines: Dict[str, int] = field(default_factory=dict)

    @property
    def t0(self) -> float:
        return min(float(r.groundtruth[0, 0]) for r in self.robots.values())


class MrclamFormatError(DataError):
    """A data file that cannot be used: not UTF-8 text, too few valid rows, or a ground-truth record
    that does not overlap the robot's odometry (truncated).  ``path`` and ``line`` (0 = the whole
    file) name the place."""

    def __init__(self, path, line: int, message: str):
        self.path, self.line = Path(path), int(line)
        super().__init__(f"{path}{f', line {line}' if line else ''}: {message}")


#: iRobot Create (the MRCLAM robots): Open Interface velocity limit 0.5 m/s per wheel, wheel track
#: 0.258 m, so |v| <= 0.5 m/s and |w| <= 2 * 0.5 / 0.258 rad/s.  An odometry line beyond them is dropped.
CREATE_MAX_SPEED = 0.5
CREATE_MAX_TURN_RATE = 2 * 0.5 / 0.258
#: [m] a ground-truth coordinate, landmark coordinate or camera range beyond this is not of a lab
MAX_COORDINATE = 100.0
#: [s] plausible stamps (the files use Unix time, about 1.25e9)
MAX_STAMP = 1e11
#: [s] a stamp further than this from its file's median stamp is off the data set's epoch (a run is < 1 h)
MAX_STAMP_SPREAD = 86400.0

_ODOMETRY_LIMITS = {0: (0.0, MAX_STAMP), 1: (-CREATE_MAX_SPEED, CREATE_MAX_SPEED),
                    2: (-CREATE_MAX_TURN_RATE, CREATE_MAX_TURN_RATE)}
_GROUNDTRUTH_LIMITS = {0: (0.0, MAX_STAMP), 1: (-MAX_COORDINATE, MAX_COORDINATE),
                       2: (-MAX_COORDINATE, MAX_COORDINATE), 3: (-4 * math.pi, 4 * math.pi)}
_MEASUREMENT_LIMITS = {0: (0.0, MAX_STAMP), 2: (0.0, MAX_COORDINATE), 3: (-2 * math.pi, 2 * math.pi)}
_LANDMARK_LIMITS = {1: (-MAX_COORDINATE, MAX_COORDINATE), 2: (-MAX_COORDINATE, MAX_COORDINATE)}


def _read_table(path: Path, ncols: int, counter: Dict[str, int], limits=None) -> np.ndarray:
    """Numeric table with '#' comments.  A line that cannot be used is dropped and counted, never
    raised: ``counter[name]`` is the number dropped from the file and ``counter[name + ":" + reason]``
    the number per reason -- ``columns`` (not ``ncols`` fields), ``not_a_number`` (only ASCII decimal
    numbers are numbers: no ``1_000``, no non-ASCII digits), ``not_finite`` (NaN, inf, overflow) and
    ``implausible`` (a value outside ``limits`` = {column: (lo, hi)}) and ``off_epoch`` (a stamp more than
    :data:`MAX_STAMP_SPREAD` from the file's median stamp, when column 0 is a stamp).  Raises
    :class:`MrclamFormatError` (file and line) for a line that is not UTF-8 text."""
    rows = []
    bad: Dict[str, int] = {}
    with open(path, "rb") as f:
        for n, raw in enumerate(f, 1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise MrclamFormatError(path, n, f"not UTF-8 text (byte 0x{raw[e.start]:02x} at column "
                                        f"{e.start + 1})") from None
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != ncols:
                reason = "columns"
            elif not s.isascii() or "_" in s:
                reason = "not_a_number"
            else:
                try:
                    vals = [float(p) for p in parts]
                except ValueError:
                    reason = "not_a_number"
                else:
                    if not all(math.isfinite(v) for v in vals):
                        reason = "not_finite"
                    elif limits and not all(lo <= vals[c] <= hi for c, (lo, hi) in limits.items()):
                        reason = "implausible"
                    else:
                        rows.append(vals)
                        continue
            bad[reason] = bad.get(reason, 0) + 1
    table = np.array(rows, dtype=float).reshape(-1, ncols)
    if limits and 0 in limits and len(table):
        # a stamp far from the file's own (median) epoch would stretch the replay over years
        off = np.abs(table[:, 0] - np.median(table[:, 0])) > MAX_STAMP_SPREAD
        if off.any():
            bad["off_epoch"] = int(off.sum())
            table = table[~off]
    if bad:
        counter[path.name] = sum(bad.values())
        for reason, k in bad.items():
            counter[f"{path.name}:{reason}"] = k
    return table


def load_mrclam(path, filtered: bool = False) -> MrclamDataset:
    """Load an ``MRCLAM_DatasetN`` directory.

    ``filtered=False`` reads ``RobotN_Measurement.dat`` (barcodes, mapped to subjects with
    ``Barcodes.dat``; unknown barcodes dropped and counted as ``"<file>:unknown_barcode"``);
    ``filtered=True`` reads the distributed ``RobotN_Measurement_x.dat`` (subjects, some outliers
    removed).  Rows are sorted by time.  Lines dropped while reading are counted in ``bad_lines``
    (:func:`_read_table`).  Raises FileNotFoundError (no such directory, or files missing) and
    :class:`MrclamFormatError` (a file not UTF-8, fewer than 2 valid odometry or ground-truth rows, a
    ground-truth record that does not overlap the robot's odometry).
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"MRCLAM directory not found: {path} (expected an MRCLAM_DatasetN folder)")
    meas_name = "Measurement_x" if filtered else "Measurement"
    needed = ["Barcodes.dat", "Landmark_Groundtruth.dat"] + [
        f"Robot{i}_{kind}.dat" for i in ROBOT_IDS for kind in ("Odometry", "Groundtruth", meas_name)]
    missing = [n for n in needed if not (path / n).is_file()]
    if missing:
        subs = sorted(p.name for p in path.glob("MRCLAM_Dataset*") if p.is_dir())
        hint = f"; it holds {', '.join(subs)}: pass one of them" if subs else ""
        raise FileNotFoundError(f"{path} is not an MRCLAM data set: missing {', '.join(missing)}{hint}")
    bad: Dict[str, int] = {}
    bc = _read_table(path / "Barcodes.dat", 2, bad, {0: (1, 99), 1: (0, 9999)}).astype(int)
    barcodes = {int(s): int(b) for s, b in bc}
    to_subject = {b: s for s, b in barcodes.items()}
    landmarks = _read_table(path / "Landmark_Groundtruth.dat", 5, bad, _LANDMARK_LIMITS)
    robots = {}
    for i in ROBOT_IDS:
        odo = _read_table(path / f"Robot{i}_Odometry.dat", 3, bad, _ODOMETRY_LIMITS)
        gt = _read_table(path / f"Robot{i}_Groundtruth.dat", 4, bad, _GROUNDTRUTH_LIMITS)
        if filtered:
            meas = _read_table(path / f"Robot{i}_Measurement_x.dat", 4, bad, _MEASUREMENT_LIMITS)
        else:
            meas = _read_table(path / f"Robot{i}_Measurement.dat", 4, bad, _MEASUREMENT_LIMITS)
            subj = np.array([to_subject.get(int(b), -1) for b in meas[:, 1]], dtype=float)
            unknown = int((subj < 0).sum())
            if unknown:
                bad[f"Robot{i}_Measurement.dat:unknown_barcode"] = unknown
            meas = meas[subj >= 0]
            meas[:, 1] = subj[subj >= 0]
        for name, table in (("Odometry", odo), ("Groundtruth", gt)):
            if len(table) < 2:
                raise MrclamFormatError(path / f"Robot{i}_{name}.dat", 0, f"{len(table)} valid rows "
                                        f"({bad.get(f'Robot{i}_{name}.dat', 0)} bad lines); at least 2 are needed")
        if gt[:, 0].max() <= odo[:, 0].min() or gt[:, 0].min() >= odo[:, 0].max():
            raise MrclamFormatError(path / f"Robot{i}_Groundtruth.dat", 0,
                                    f"the ground truth ({gt[:, 0].min():.3f}-{gt[:, 0].max():.3f} s) does not "
                                    f"overlap the odometry ({odo[:, 0].min():.3f}-{odo[:, 0].max():.3f} s); "
                                    "is the file truncated?")
        # a measurement stamped outside the robot's own odometry span is of another epoch (never replayed)
        outside = (meas[:, 0] < odo[:, 0].min() - MAX_STAMP_SPREAD) | (meas[:, 0] > odo[:, 0].max() + MAX_STAMP_SPREAD)
        if outside.any():
            name = f"Robot{i}_Measurement{'_x' if filtered else ''}.dat"
            bad[name] = bad.get(name, 0) + int(outside.sum())
            bad[f"{name}:off_epoch"] = bad.get(f"{name}:off_epoch", 0) + int(outside.sum())
            meas = meas[~outside]
        robots[i] = RobotLog(odo[np.argsort(odo[:, 0], kind="stable")],
                             meas[np.argsort(meas[:, 0], kind="stable")],
                             gt[np.argsort(gt[:, 0], kind="stable")])
    return MrclamDataset(path, robots, landmarks, barcodes, bad)


# ---------------------------------------------------------------------------------------------------
# odometry: exact integration of the commands, resampling onto the replay grid
# ---------------------------------------------------------------------------------------------------

def step_average_velocity(odo: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Average (v, w) over each grid interval (t_{k-1}, t_k] of the piecewise-constant commands
    (zero before the first command).  Returns (K, 2); row 0 is zero."""
    t = odo[:, 0]
    out = np.zeros((len(t_grid), 2))
    for c in (0, 1):
        val = odo[:, 1 + c]
        cum = np.concatenate([[0.0], np.cumsum(val[:-1] * np.diff(t))])  # integral at sample times
        # integral at arbitrary times: cum[j] + val[j] (tq - t[j]) with j the last sample <= tq
        j = np.searchsorted(t, t_grid, side="right") - 1
        I = np.where(j >= 0, cum[np.maximum(j, 0)] + val[np.maximum(j, 0)] * (t_grid - t[np.maximum(j, 0)]), 0.0)
        out[1:, c] = np.diff(I) / np.diff(t_grid)
    return out


def integrate_odometry(odo: np.ndarray, t_query: np.ndarray, x0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Dead reckoning from the commands, exactly: the command logged at t_i is in force on
    [t_i, t_{i+1}) (the last one until the end, zero before the first), and every constant-(v, w)
    piece is integrated as an exact circular arc.  ``x0`` is the pose at ``t_query[0]``; returns the
    poses at ``t_query`` (sorted), heading unwrapped."""
    tq = np.asarray(t_query, dtype=float)
    ts = odo[:, 0]
    tm = np.union1d(ts[(ts > tq[0]) & (ts < tq[-1])], tq)
    j = np.searchsorted(ts, tm, side="right") - 1
    v = np.where(j >= 0, odo[np.maximum(j, 0), 1], 0.0)[:-1]
    w = np.where(j >= 0, odo[np.maximum(j, 0), 2], 0.0)[:-1]
    dt = np.diff(tm)
    th = float(x0[2]) + np.concatenate([[0.0], np.cumsum(w * dt)])
    a, b = th[:-1], th[1:]
    small = np.abs(w * dt) < 1e-9
    ws = np.where(small, 1.0, w)
    dx = np.where(small, v * dt * np.cos(0.5 * (a + b)), v / ws * (np.sin(b) - np.sin(a)))
    dy = np.where(small, v * dt * np.sin(0.5 * (a + b)), -v / ws * (np.cos(b) - np.cos(a)))
    X = np.column_stack([float(x0[0]) + np.concatenate([[0.0], np.cumsum(dx)]),
                         float(x0[1]) + np.concatenate([[0.0], np.cumsum(dy)]), th])
    return X[np.searchsorted(tm, tq)]


def odometry_increments(odo: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Exact body-frame pose increments (dx, dy, dtheta) over each grid interval (t_{k-1}, t_k]
    (frame of the pose at t_{k-1}); row 0 is zero.  ``compose(x_{k-1}, d_k)`` is the exact arc."""
    X = integrate_odometry(odo, t_grid)
    d = np.zeros((len(t_grid), 3))
    c, s = np.cos(X[:-1, 2]), np.sin(X[:-1, 2])
    ex, ey = np.diff(X[:, 0]), np.diff(X[:, 1])
    d[1:, 0] = c * ex + s * ey
    d[1:, 1] = -s * ex + c * ey
    d[1:, 2] = np.diff(X[:, 2])
    return d


def groundtruth_on_grid(gt: np.ndarray, t_grid: np.ndarray, max_gap: float = 0.5):
    """Interpolated ground-truth poses (K, 3) and a validity mask (inside the record, no gap > max_gap)."""
    t = gt[:, 0]
    th = np.unwrap(gt[:, 3])
    pose = np.column_stack([np.interp(t_grid, t, gt[:, 1]), np.interp(t_grid, t, gt[:, 2]),
                            rel.wrap(np.interp(t_grid, t, th))])
    j = np.searchsorted(t, t_grid)
    inside = (j > 0) & (j < len(t))
    jj = np.clip(j, 1, len(t) - 1)
    gap = t[jj] - t[jj - 1]
    return pose, inside & (gap <= max_gap)


def dead_reckoning_rmse(data: MrclamDataset, robots=None, t_end: Optional[float] = None):
    """Odometry alone, outside the replay grid: each robot starts at its ground-truth pose at its
    first odometry time, is integrated exactly (:func:`integrate_odometry`) and compared with every
    ground-truth sample up to ``t_end`` (seconds from ``data.t0``; default the common span, i.e. the
    earliest end of any robot's odometry or ground truth).  Returns ``({robot: RMSE}, pooled RMSE)``."""
    robots = tuple(sorted(data.robots)) if robots is None else tuple(robots)
    t0 = data.t0
    if t_end is None:
        t_end = min(min(float(r.odometry[-1, 0]), float(r.groundtruth[-1, 0])) for r in data.robots.values()) - t0
    per, errs = {}, []
    for r in robots:
        log = data.robots[r]
        g = log.groundtruth
        ts = log.odometry[0, 0]
        m = (g[:, 0] >= ts) & (g[:, 0] <= t0 + t_end)
        th = np.unwrap(g[:, 3])
        x0 = (np.interp(ts, g[:, 0], g[:, 1]), np.interp(ts, g[:, 0], g[:, 2]), np.interp(ts, g[:, 0], th))
        X = integrate_odometry(log.odometry, np.concatenate([[ts], g[m, 0]]), x0)[1:]
        e = np.hypot(X[:, 0] - g[m, 1], X[:, 1] - g[m, 2])
        per[r] = float(np.sqrt(np.mean(e**2)))
        errs.append(e)
    return per, float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
