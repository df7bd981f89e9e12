"""UTIAS MRCLAM data set: loader and a numpy replay of dead reckoning, TCLA, ECLA and ECLA-CI.

Data: Leung, Halpern, Barfoot, Liu, "The UTIAS multi-robot cooperative localization and mapping
dataset", IJRR 30(8), 2011 (http://asrl.utias.utoronto.ca/datasets/mrclam/).  Nothing is copied into
the repository; :func:`load_mrclam` takes the path of an ``MRCLAM_DatasetN`` directory, and
:func:`find_data_dir` locates ``shared/data`` through ``$EVLOC_DATA`` or by walking up from the
current directory and from this package.

Files: ``RobotN_Odometry.dat`` (t, v, w commands, ~67 Hz), ``RobotN_Measurement.dat`` (t, barcode,
range, bearing; camera), ``RobotN_Groundtruth.dat`` (t, x, y, theta; Vicon), ``Barcodes.dat``
(subject -> barcode; subjects 1-5 are the robots), ``Landmark_Groundtruth.dat``.

Replay (:func:`replay`): a fixed grid of period ``Ts``; each robot's odometry is averaged over every
step (exact integral of the piecewise-constant commands); camera measurements of other robots are
taken at the first step after their time stamp.  Each robot runs :class:`OdometryEKF`; one robot
(configurable, ``advanced``) also receives its ground-truth pose plus Gaussian noise at
``global_rate`` Hz (a member of G_RA).  The others fuse odometry and robot-to-robot range/bearing only
(landmarks are not used).  Exchanges go through the real wire format of
:mod:`evloc_drake.estimation.messages` (encode -> validate -> decode), so message and byte counts are real.

Methods:
- ``"dr"``: dead reckoning (no exchange).
- ``"tcla"`` (Alg. 13): at every step, every robot that detects a neighbour exchanges with it (request
  + reply); both ends fuse all rows available to them at that step in one stacked EKF update.
- ``"ecla"`` (Alg. 14): a robot initiates only when its R_A > R_A,lim and it detects a neighbour this
  step; replies always; sequential pose-block updates with z_r (7.2)-(7.4) from the best neighbour
  (lowest R_r).  ``fusion="ci"`` uses covariance intersection.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation import messages as mg
from evloc_drake.models import relative as rel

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


def _read_table(path: Path, ncols: int, counter: Dict[str, int]) -> np.ndarray:
    """Numeric table with '#' comments.  Malformed lines (wrong column count, non-numbers, NaN) are
    skipped and counted in ``counter[path.name]``, never raised."""
    rows = []
    bad = 0
    with open(path) as f:
        for line in f:
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != ncols:
                bad += 1
                continue
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                bad += 1
                continue
            if not all(math.isfinite(v) for v in vals):
                bad += 1
                continue
            rows.append(vals)
    if bad:
        counter[path.name] = bad
    return np.array(rows, dtype=float).reshape(-1, ncols)


def load_mrclam(path, filtered: bool = False) -> MrclamDataset:
    """Load an ``MRCLAM_DatasetN`` directory.

    ``filtered=False`` reads ``RobotN_Measurement.dat`` (barcodes, mapped to subjects with
    ``Barcodes.dat``; unknown barcodes dropped and counted); ``filtered=True`` reads the distributed
    ``RobotN_Measurement_x.dat`` (subjects, some outliers removed).  Rows are sorted by time.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"MRCLAM directory not found: {path}")
    bad: Dict[str, int] = {}
    bc = _read_table(path / "Barcodes.dat", 2, bad).astype(int)
    barcodes = {int(s): int(b) for s, b in bc}
    to_subject = {b: s for s, b in barcodes.items()}
    landmarks = _read_table(path / "Landmark_Groundtruth.dat", 5, bad)
    robots = {}
    for i in ROBOT_IDS:
        odo = _read_table(path / f"Robot{i}_Odometry.dat", 3, bad)
        gt = _read_table(path / f"Robot{i}_Groundtruth.dat", 4, bad)
        if filtered:
            meas = _read_table(path / f"Robot{i}_Measurement_x.dat", 4, bad)
        else:
            meas = _read_table(path / f"Robot{i}_Measurement.dat", 4, bad)
            subj = np.array([to_subject.get(int(b), -1) for b in meas[:, 1]], dtype=float)
            unknown = int((subj < 0).sum())
            if unknown:
                bad[f"Robot{i}_Measurement.dat:unknown_barcode"] = unknown
            meas = meas[subj >= 0]
            meas[:, 1] = subj[subj >= 0]
        robots[i] = RobotLog(odo[np.argsort(odo[:, 0], kind="stable")],
                             meas[np.argsort(meas[:, 0], kind="stable")],
                             gt[np.argsort(gt[:, 0], kind="stable")])
    return MrclamDataset(path, robots, landmarks, barcodes, bad)


# ---------------------------------------------------------------------------------------------------
# resampling onto the replay grid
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


# ---------------------------------------------------------------------------------------------------
# replay
# ---------------------------------------------------------------------------------------------------

@dataclass
class ReplayConfig:
    method: str = "ecla"             # "dr" | "tcla" | "ecla"
    fusion: str = "kf"               # "kf" | "ci"   (ECLA relative update)
    ecla_model: str = "pose"         # "pose" (z_r of (7.2)-(7.4)) | "rb" (rows of (7.1))
    ra_lim: float = 3.0
    robot_area: float = CREATE_AREA
    best_only: bool = True
    case2_model: str = "coupled"     # Case-2 z_r: "thesis" (theta1 exact) | "theta_var" | "coupled"
    max_range: float = 6.0           # D_r: camera detections farther than this are refused
    max_score: float = math.inf      # discard neighbours whose trace(R_r[xy]) exceeds this
    gate: float = 20.0               # per-row innovation gate (camera outliers; 6 starves overconfident filters)
    mutual_window: float = 0.5       # a reply carries the responder's measurement of us if this recent
    use_requests: bool = True        # a robot whose event is active also fuses the requester's i_T
    Ts: float = 0.05
    t_start: float = 16.5            # [s] after the first ground-truth stamp (all odometry running)
    duration: float = math.inf
    advanced: tuple = (1,)
    global_rate: float = 1.0         # Hz, ground-truth pose for the advanced robots
    global_sigma: tuple = (0.05, 0.05, 0.02)
    advanced_fuse_relative: bool = False
    sigma_rho: float = 0.12
    sigma_phi: float = 0.03
    odometry: co.OdometryEKF = field(default_factory=lambda: co.OdometryEKF(
        a_v=0.15, b_v=0.01, a_w=0.15, b_w=0.03, q_p=(1e-5, 1e-5, 1e-5)))
    P0: tuple = (1e-4, 1e-4, 1e-4)
    seed: int = 0
    keep_log: bool = False

    def label(self) -> str:
        if self.method == "ecla":
            f = "-CI" if self.fusion == "ci" else ""
            m = "" if self.ecla_model == "pose" else "-rb"
            return f"ECLA{f}{m} R_A,lim={self.ra_lim:g}"
        return self.method.upper()


@dataclass
class ReplayResult:
    config: ReplayConfig
    t: np.ndarray                    # (K,) seconds from the first ground-truth stamp
    robots: tuple
    est: np.ndarray                  # (K, N, 3)
    P: np.ndarray                    # (K, N, 3, 3)
    truth: np.ndarray                # (K, N, 3)
    valid: np.ndarray                # (K, N) ground truth available
    log: mg.MessageLog
    updates: Dict[int, int]          # cooperative corrections per robot
    refused: Dict[str, int]          # measurements / updates refused, by reason
    validator_counts: Dict[int, int]  # Reason -> count, summed over robots

    def _sel(self, robots):
        robots = [r for r in self.robots if r not in self.config.advanced] if robots is None else robots
        return [self.robots.index(r) for r in robots]

    def position_errors(self):
        return np.hypot(self.est[..., 0] - self.truth[..., 0], self.est[..., 1] - self.truth[..., 1])

    def rmse(self, robot) -> float:
        i = self.robots.index(robot)
        e = self.position_errors()[:, i][self.valid[:, i]]
        return float(np.sqrt(np.mean(e**2)))

    def group_rmse(self, robots=None) -> float:
        """Position RMSE pooled over the non-advanced robots (default)."""
        idx = self._sel(robots)
        e = self.position_errors()[:, idx][self.valid[:, idx]]
        return float(np.sqrt(np.mean(e**2)))

    def nees_position(self, robots=None) -> float:
        """Mean 2-D position NEES over steps and non-advanced robots (2 for a consistent filter)."""
        idx = self._sel(robots)
        vals = []
        for i in idx:
            e = self.est[:, i, :2] - self.truth[:, i, :2]
            Pxy = self.P[:, i, :2, :2]
            det = Pxy[:, 0, 0] * Pxy[:, 1, 1] - Pxy[:, 0, 1] ** 2
            q = (Pxy[:, 1, 1] * e[:, 0]**2 - 2 * Pxy[:, 0, 1] * e[:, 0] * e[:, 1] + Pxy[:, 0, 0] * e[:, 1]**2) / det
            ok = self.valid[:, i] & (det > 0)
            vals.append(q[ok])
        return float(np.mean(np.concatenate(vals)))

    def mean_trace(self, robots=None) -> float:
        idx = self._sel(robots)
        return float(np.mean(self.P[:, idx, 0, 0] + self.P[:, idx, 1, 1]))

    def messages(self, robot=None) -> int:
        return self.log.total_messages if robot is None else self.log.messages(robot)


class _Agent:
    """Per-robot replay state: filter, trigger, validator, sequence counter, latest detections."""

    def __init__(self, rid, cfg: ReplayConfig, x0, known):
        self.id = rid
        self.x = np.array(x0, dtype=float)
        self.P = np.diag(cfg.P0).astype(float)
        self.trigger = co.CooperativeTrigger(co.TriggerConfig(ra_lim=cfg.ra_lim, robot_area=cfg.robot_area))
        self.validator = mg.MessageValidator(rid, known, detection_range=cfg.max_range)
        self.seq = 0
        self.last_seen: Dict[int, tuple] = {}   # target -> (t, rho, phi)
        self.v_global = np.zeros(3)


def replay(data: MrclamDataset, cfg: ReplayConfig) -> ReplayResult:
    """Run one method over the data set.  Deterministic for a given ``cfg.seed``."""
    if cfg.method not in ("dr", "tcla", "ecla"):
        raise ValueError(f"unknown method {cfg.method!r}")
    robots = tuple(sorted(data.robots))
    N = len(robots)
    col = {r: i for i, r in enumerate(robots)}
    t0 = data.t0
    t_end = min(float(r.odometry[-1, 0]) for r in data.robots.values()) - t0
    t_end = min(t_end, cfg.t_start + cfg.duration)
    tg = np.arange(cfg.t_start, t_end + 1e-9, cfg.Ts)
    K = len(tg)
    vel = {r: step_average_velocity(data.robots[r].odometry, tg + t0) for r in robots}
    truth = np.zeros((K, N, 3))
    valid = np.zeros((K, N), dtype=bool)
    for r in robots:
        truth[:, col[r]], valid[:, col[r]] = groundtruth_on_grid(data.robots[r].groundtruth, tg + t0)

    refused = {"beyond_D_r": 0, "not_a_robot": 0, "self": 0, "gated": 0, "no_global": 0}
    # detections binned per step: step k gets measurements with t in (t_{k-1}, t_k]
    det_by_step: Dict[int, list] = {}
    for r in robots:
        m = data.robots[r].measurements
        for t, subj, rho, phi in m:
            s = int(subj)
            if s not in col:
                refused["not_a_robot"] += 1
                continue
            if s == r:
                refused["self"] += 1
                continue
            if not (0.0 < rho <= cfg.max_range):
                refused["beyond_D_r"] += 1
                continue
            k = int(math.ceil((t - t0 - cfg.Ts * 1e-9 - tg[0]) / cfg.Ts)) if K else -1
            if 1 <= k < K:
                det_by_step.setdefault(k, []).append((r, s, float(rho), float(phi), float(t - t0)))

    rng = np.random.default_rng(cfg.seed)
    gstride = max(1, int(round(1.0 / (cfg.global_rate * cfg.Ts)))) if cfg.global_rate > 0 else 0
    gsig = np.asarray(cfg.global_sigma, dtype=float)
    Rg = np.diag(gsig**2)
    agents = {r: _Agent(r, cfg, truth[0, col[r]], robots) for r in robots}
    log = mg.MessageLog(robots, keep_entries=cfg.keep_log)
    updates = {r: 0 for r in robots}
    est = np.zeros((K, N, 3))
    Ps = np.zeros((K, N, 3, 3))
    vr, vp = cfg.sigma_rho**2, cfg.sigma_phi**2
    odo = cfg.odometry

    def send(kind, a: _Agent, b: _Agent, t, rho=math.nan, phi=math.nan):
        """a -> b through the wire; returns the validated NeighbourInfo or None."""
        a.seq += 1
        msg = mg.CoopMessage(kind, a.id, b.id, a.seq, t, a.x, a.P, a.v_global, rho, phi, 0.0)
        raw = mg.encode(msg)
        log.tx(t, a.id, b.id, kind, len(raw))
        reason, m = b.validator.check(raw, t)
        log.rx(t, b.id, a.id, kind, len(raw), reason)
        return None if m is None else m.to_info()

    def own_view_of(a: _Agent, target, t):
        """a's latest measurement of target if recent enough (the relative field of a message)."""
        s = a.last_seen.get(target)
        if s is None or t - s[0] > cfg.mutual_window:
            return math.nan, math.nan
        return s[1], s[2]

    def fuse(a: _Agent, infos, dets, t):
        if cfg.method == "tcla":
            x, P, st, n = co.tcla_update(a.x, a.P, infos, dets, vr, vp, gate=cfg.gate)
            if st == co.OK:
                a.x, a.P = x, P
                updates[a.id] += 1
                return True
            if st == co.REFUSED_GATE:
                refused["gated"] += 1
            return False
        if cfg.ecla_model == "rb":
            x, P, n, nb = co.ecla_rb_update(a.x, a.P, infos, dets, vr, vp, fusion=cfg.fusion, gate=cfg.gate)
        else:
            meas = co.relative_measurements(
                a.x, infos, dets, vr, vp,
                own_var_theta=a.P[2, 2] if cfg.case2_model == "theta_var" else None,
                case2_heading_coupled=cfg.case2_model == "coupled")
            kept, _ = co.select_measurements(meas, cfg.best_only, cfg.max_range, cfg.max_score)
            x, P, n, nb = co.ecla_update(a.x, a.P, kept, fusion=cfg.fusion, gate=cfg.gate)
        refused["gated"] += nb
        if n:
            a.x, a.P = x, P
            updates[a.id] += 1
            a.trigger.contacted([i.sender for i in infos])
            return True
        return False

    coop = cfg.method != "dr"
    for k in range(K):
        t = float(tg[k])
        # 1. local prediction with the step-averaged odometry
        if k > 0:
            for r in robots:
                a = agents[r]
                v, w = vel[r][k]
                a.x, a.P = odo.predict(a.x, a.P, float(v), float(w), cfg.Ts)
                a.v_global = np.array([v * math.cos(a.x[2]), v * math.sin(a.x[2]), w])
        # 2. global pose for the advanced robots (G_RA)
        if gstride and k > 0 and k % gstride == 0:
            for r in cfg.advanced:
                if r not in col:
                    continue
                if not valid[k, col[r]]:
                    refused["no_global"] += 1
                    continue
                z = truth[k, col[r]] + gsig * rng.standard_normal(3)
                a = agents[r]
                a.x, a.P, _, _ = co.pose_correct(a.x, a.P, z, np.eye(3), Rg)
        # 3. detections of this step
        dets_k = det_by_step.get(k, [])
        by_obs: Dict[int, Dict[int, co.Detection]] = {}
        for (r, s, rho, phi, tm) in dets_k:
            agents[r].last_seen[s] = (tm, rho, phi)
            by_obs.setdefault(r, {})[s] = co.Detection(s, rho, phi)
        # 4. cooperation
        if coop and by_obs:
            may_fuse = {r: (cfg.advanced_fuse_relative or r not in cfg.advanced) for r in robots}
            if cfg.method == "tcla":
                inbox: Dict[int, list] = {r: [] for r in robots}
                for r, dets in by_obs.items():
                    a = agents[r]
                    for s in dets:
                        b = agents[s]
                        rq = send(mg.REQUEST, a, b, t, dets[s].rho, dets[s].phi)
                        if rq is not None:
                            inbox[s].append(rq)
                        rp = send(mg.REPLY, b, a, t, *own_view_of(b, r, t))
                        if rp is not None:
                            inbox[r].append(rp)
                for r in robots:
                    if inbox[r] and may_fuse[r]:
                        # one info per neighbour: keep the one carrying a relative measurement
                        per = {}
                        for info in inbox[r]:
                            if info.sender not in per or (info.sees_us and not per[info.sender].sees_us):
                                per[info.sender] = info
                        fuse(agents[r], list(per.values()), by_obs.get(r, {}), t)
            else:  # ECLA: event-triggered requests
                for r, dets in by_obs.items():
                    a = agents[r]
                    if not may_fuse[r]:
                        continue
                    reasons, _ = a.trigger.check(a.P, dets.keys(), a.x)
                    if not reasons:
                        continue
                    infos = []
                    for s in dets:
                        b = agents[s]
                        rq = send(mg.REQUEST, a, b, t, dets[s].rho, dets[s].phi)
                        rp = send(mg.REPLY, b, a, t, *own_view_of(b, r, t))
                        if rp is not None:
                            infos.append(rp)
                        # the responder may use the request if its own event is active
                        if cfg.use_requests and rq is not None and may_fuse[s] and \
                                b.trigger.ra(b.P) > cfg.ra_lim:
                            fuse(b, [rq], by_obs.get(s, {}), t)
                    if infos:
                        fuse(a, infos, dets, t)
        for r in robots:
            est[k, col[r]] = agents[r].x
            Ps[k, col[r]] = agents[r].P

    vc: Dict[int, int] = {}
    for a in agents.values():
        for reason, n in a.validator.counts.items():
            vc[int(reason)] = vc.get(int(reason), 0) + n
    return ReplayResult(cfg, tg, robots, est, Ps, truth, valid, log, updates, refused, vc)


def run_methods(data: MrclamDataset, configs: Sequence[ReplayConfig]) -> List[ReplayResult]:
    return [replay(data, c) for c in configs]


def standard_configs(base: Optional[ReplayConfig] = None, ra_lims=(1.0, 3.0, 6.0, 12.0)):
    """Dead reckoning, TCLA, ECLA at several R_A,lim, and ECLA-CI at the same limits."""
    base = base or ReplayConfig()
    out = [replace(base, method="dr"), replace(base, method="tcla")]
    out += [replace(base, method="ecla", ra_lim=r) for r in ra_lims]
    out += [replace(base, method="ecla", fusion="ci", ra_lim=r) for r in ra_lims]
    return out
