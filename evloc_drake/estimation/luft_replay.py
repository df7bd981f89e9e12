"""MRCLAM replay with the decentralized fusion of :mod:`evloc_drake.estimation.fusion_luft` (beyond the
thesis), optionally with the known landmarks.  numpy only, in-process (synchronous) delivery.

Per grid step of ``Ts``:

1. prediction of every robot with its odometry: mean by the exact arc of the commands, covariance (5.42)
   of :class:`~evloc_drake.estimation.cooperative.OdometryEKF` (its ``Q`` is ``predict`` from ``P = 0``),
   ``F = A_p`` of :func:`~evloc_drake.models.differential.pose_jacobians`; every factor is propagated.
   The commands are what the Create is told: their speeds are scaled by ``1 + speed_scale``, the error
   the advanced robots measure on their own noisy global fixes (:func:`speed_scale_error`), and the
   speed noise also carries a residual scale error (:func:`speed_noise_with_scale_error`);
2. the advanced robots' global pose (ground truth + seeded noise, ``global_rate`` Hz): private update;
3. ``landmarks=True``: every landmark observation of the step, a private update with the range/bearing
   of :mod:`evloc_drake.models.landmark` (the own pose referred to the observation's stamp with the own
   odometry) and the camera model of :mod:`~evloc_drake.estimation.landmark_fusion` (range sd growing
   with range, chi-square outliers refused and counted, the shared error inflated per camera);
4. cooperation, with the robots' own camera observations of each other:

   - ``"tcla"`` (Alg. 13's schedule): every robot that observes a neighbour this step exchanges with it
     (REQUEST, REPLY) and its observations of this step are fused;
   - ``"ecla"`` (Alg. 14's event): a robot whose R_A (6.7) exceeds ``ra_lim`` while it observes a
     neighbour keeps observing for ``ecla_defer`` s, then exchanges with the neighbour it observed in
     the last ``ecla_window`` s with the lowest R_A last heard (``ecla_peers="best"``, Alg. 14's choice)
     and fuses those observations; the responder fuses its own buffered observations of the requester
     if its own event is active (no further message).  When the responder fused the observations itself
     (it is the more uncertain one) it sends no reply: it would carry nothing (TCLA keeps the reply).
     With ``message_budget_per_min > 0`` the limit is one shared by the group and adapted to that many
     messages sent per minute, at most floor(B) in any 60 s (:class:`~evloc_drake.estimation.budget.GroupBudget`,
     as the kf replay and the group diagram use it): an event reserves room for its exchange, a pair
     without room is not requested, a push needs the group within budget.

   Each observation is fused once, by one robot: the more uncertain robot of the pair (trace of P_xy,
   ``fuser="uncertain"``, default: the observed robot then uses the observation that travels in the
   request), the observer (``"observer"``), or the observer with the two-sided joint update and a third
   message carrying the peer's half (``"joint"``).  Pairwise updates are iterated EKFs (``iterations``).  Observations are referred to their stamps: the observer's pose through its
   own odometry, the other robot's by shifting its message pose with its global velocity (§2.6.5).

Every message is the 79-byte pose message of :mod:`evloc_drake.estimation.messages` plus the factor
fields of :mod:`~evloc_drake.estimation.fusion_luft` (``EXTRA_BYTES``); messages are counted as the
thesis does (each transmission once by its sender and once by its receiver, an exchange = 4).

Camera errors are correlated in time: against robot 1's ground truth (robot 1 is the advanced robot,
not evaluated), the autocorrelation of its landmark range and bearing residuals at lags 0.5-40 s fits
``c exp(-lag / T)`` with c = 0.78 and T = 22 s (``bias_fraction``, ``bias_tau``).  Fusing every
observation as independent then counts the same error many times.  ``bias_model="inflate"`` (default)
scales the variance of a channel's (observer, target) next observation by ``1 + c n``, n the
exponentially weighted count of its earlier observations (:meth:`LuftReplay.observation_scale`);
``"state"`` estimates a Gauss-Markov bias per channel in the observer's state instead (the observer must
then fuse).  The other parameters are the replay's priors (odometry noise, camera ``sigma_rho`` /
``sigma_phi``, global-pose noise, gate) and ``R_A,lim`` from them (:meth:`LuftReplayConfig.ra_limit`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np

from evloc_drake.data import landmarks as lmk
from evloc_drake.data import mrclam as mc
from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation import events
from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import landmark_fusion as lmf
from evloc_drake.estimation import messages as mg
from evloc_drake.estimation.batch_correction import back_propagate
from evloc_drake.estimation.budget import GroupBudget
from evloc_drake.estimation.mrclam_replay import MRCLAM_ODOMETRY_PRIOR, due_global_fixes, push_unneeded
from evloc_drake.models import differential
from evloc_drake.models import relative as rel
from evloc_drake.validation import ConfigError, check_fields

#: message size with the factor fields
LUFT_WIRE_SIZE = mg.WIRE_SIZE + fl.EXTRA_BYTES
CREATE_AREA = math.pi * 0.17**2

#: the odometry-noise prior of the thesis-form replay (estimation.mrclam_replay): a_v = 0.15 per unit speed
PRIOR_A_V = MRCLAM_ODOMETRY_PRIOR.a_v
#: sd of a Create's systematic speed-scale error (commanded speed against the speed it drives): the advanced
#: robot's own value, sum of its along-track displacement / commanded distance - 1 = -0.045 on dataset 6
#: (:func:`speed_scale_error`), within the few-% wheel/floor calibration errors of differential robots
SPEED_SCALE_SD = 0.045
#: [s] the horizon over which the filter carries an error before independent relative information arrives:
#: the camera errors' correlation time (``bias_tau``, fitted on the advanced robot's landmark residuals)
SYSTEMATIC_HORIZON = 22.0


def speed_noise_with_scale_error(a_v: float = PRIOR_A_V, scale_sd: float = SPEED_SCALE_SD,
                                 horizon: float = SYSTEMATIC_HORIZON) -> float:
    """The white speed-noise coefficient a_v [1/sqrt(Hz)] that also carries a systematic speed-scale error.

    The commanded speed v is what the Create is told, not what it drives: a scale error eps (wheel radius,
    floor, acceleration lag) makes an along-track error eps d that grows with the distance d, not with its
    square root.  A white velocity noise (a_v |v|)^2 per second (the (5.42) form of OdometryEKF) cannot
    grow like that; it matches the scale error's variance ``scale_sd^2 v^2 H^2`` at the horizon H when
    ``a_v^2 = a_v,prior^2 + scale_sd^2 H``.  With the prior 0.15, sd 0.045 and H = 22 s: 0.259."""
    return math.sqrt(a_v * a_v + scale_sd * scale_sd * horizon)


def speed_scale_error(odometry: np.ndarray, poses: np.ndarray, window: float = 1.0) -> float:
    """Systematic speed-scale error of one robot from a track of its poses (rows t, x, y, theta): the
    along-track displacement over windows of ``window`` s (in the heading at the window start), summed,
    divided by the commanded distance over the same windows, minus 1.  Pose noise telescopes in the sum, so
    a robot with a noisy global pose (the advanced robot's) can measure it."""
    t0, t1 = max(odometry[0, 0], poses[0, 0]), min(odometry[-1, 0], poses[-1, 0])
    tg = np.arange(t0, t1 + 1e-9, window)
    if len(tg) < 3:
        raise ValueError("speed_scale_error needs at least two windows of poses and odometry")
    th = np.unwrap(poses[:, 3])
    x, y, h = (np.interp(tg, poses[:, 0], c) for c in (poses[:, 1], poses[:, 2], th))
    along = np.cos(h[:-1]) * np.diff(x) + np.sin(h[:-1]) * np.diff(y)
    cmd = mc.step_average_velocity(odometry, tg)[1:, 0] * window
    dist = float(np.sum(np.abs(cmd)))
    if dist <= 0.0:
        raise ValueError("speed_scale_error: the robot never moved")
    return float(np.sum(along * np.sign(cmd)) / dist - 1.0)


def mrclam_luft_odometry() -> co.OdometryEKF:
    """The Luft replay's odometry noise: the prior with the speed-scale error (see
    :func:`speed_noise_with_scale_error`); turn-rate terms are the prior's (the advanced robot's heading
    errors stay inside them: segment NEES of the heading 0.4-0.7 over 1-40 s)."""
    from dataclasses import replace
    return replace(MRCLAM_ODOMETRY_PRIOR, a_v=speed_noise_with_scale_error())


_CHOICES = dict(method=("dr", "tcla", "ecla"), fuser=("observer", "uncertain", "joint"),
                ecla_peers=("all", "best", "better"), bias_model=("state", "inflate"), third_party=("luft", "bound"))


@dataclass
class LuftReplayConfig:
    method: str = "tcla"              # "dr" | "tcla" | "ecla"
    landmarks: bool = False
    advanced: tuple = (1,)
    fuser: str = "uncertain"          # who fuses an observation (see the module docstring)
    ra_lim: Optional[float] = None    # ECLA: R_A,lim (6.7); None: 9 pi sigma_rho^2 / A_R (see ra_limit)
    robot_area: float = CREATE_AREA
    ecla_window: float = 2.0          # [s]
    ecla_defer: float = 1.0           # [s]
    use_requests: bool = True
    #: no REPLY when the responder fused the observations itself (it would carry no information);
    #: None: ECLA yes, TCLA no (Alg. 13's request + reply, the baseline of "% of TCLA's messages")
    reply_only_if_informative: Optional[bool] = None
    #: ECLA requests: the "best" neighbour observed in the window (Alg. 14: the lowest R_A last heard) |
    #: "all" of them | "better": the best one if it knows its position better than we do
    ecla_peers: str = "best"
    responder_fuses: str = "event"    # ECLA responder fuses its own observations of the requester: "event" (its event active) | "always"
    push_only_if_needed: bool = True  # no push to a robot whose last message said R_A <= R_A,lim (mrclam_replay.push_unneeded)
    altruistic_interval: float = 5.0  # ECLA: [s] push our latest observation to the robot we see at most this often (0: off)
    align_acc: float = 0.1            # [m/s^2] acceleration std of the velocity shift of a message pose to an observation stamp
    iterations: int = 5               # iterated EKF in each pairwise update (1 = a single EKF step)
    Ts: float = 0.05
    max_range: float = 6.0
    gate: float = 20.0
    global_rate: float = 1.0
    global_sigma: tuple = (0.05, 0.05, 0.02)
    sigma_rho: float = 0.12
    sigma_phi: float = 0.02
    range_scale: float = 1.0          # camera ranges are divided by this (a scale error measured on the advanced robot)
    landmark_sigma_rho: Optional[float] = None   # None: the camera's sigma_rho
    landmark_sigma_phi: Optional[float] = None
    #: landmark camera model; None: landmark_fusion.LandmarkCamera.from_priors(landmark sigma_rho, sigma_phi, max_range)
    landmark_camera: Optional[lmf.LandmarkCamera] = None
    odometry: co.OdometryEKF = field(default_factory=mrclam_luft_odometry)
    P0: tuple = (1e-4, 1e-4, 1e-4)
    #: commanded speeds are multiplied by 1 + speed_scale; None: measured on the advanced robots' global
    #: fixes (LuftReplay.measured_speed_scale; 0 without an advanced robot)
    speed_scale: Optional[float] = None
    duration: float = math.inf
    min_interval: float = 0.0        # [s] at most one observation per (observer, target) this often
    bias_fraction: float = 0.78      # share of the camera error variance that is a slowly varying bias
    bias_tau: float = 22.0           # [s] its correlation time (first-order Gauss-Markov)
    bias_model: str = "inflate"      # "state": a bias state per channel | "inflate": see observation_scale
    seed: int = 0
    #: cross terms with robots outside an exchanging pair: "luft" (Luft et al.'s approximation) | "bound"
    #: (fusion_luft.LuftRobot.bounded_prior; +24 bytes per message)
    third_party: str = "luft"
    #: ECLA: > 0: one R_A,lim shared by the group and adapted to this many messages (sent) per minute, with
    #: the hard 60-s window (estimation.budget.GroupBudget); 0: the fixed ra_lim
    message_budget_per_min: float = 0.0

    def __post_init__(self):
        pos, nonneg = (0.0, math.inf, False), (0.0, math.inf, True)
        check_fields(self, _CHOICES, dict(
            {n: pos for n in ("robot_area", "max_range", "duration", "sigma_rho", "sigma_phi", "bias_tau")},
            **{n: nonneg for n in ("ecla_window", "ecla_defer", "global_rate", "gate", "altruistic_interval",
                                   "align_acc", "min_interval", "message_budget_per_min")},
            bias_fraction=(0.0, 1.0, True),
            **({} if self.ra_lim is None else {"ra_lim": pos}), range_scale=pos,
            Ts=(0.0, 1.0, False)), prefix="LuftReplayConfig.")
        if self.third_party == "bound" and self.fuser == "joint":      # apply_peer_result keeps no bound
            raise ConfigError("LuftReplayConfig.third_party = 'bound' needs fuser 'observer' or 'uncertain' "
                              "(the joint update does not track the third-party parts)")

    def ra_limit(self) -> float:
        """R_A,lim: the given one, or from the priors: R_A (6.7) of a circular uncertainty whose sd is the
        camera's range sd, ``9 pi sigma_rho^2 / A_R`` (a robot asks when it knows its position worse than
        one observation measures a distance): 4.49 for sigma_rho = 0.12 m and the Create's 0.34 m disc."""
        return self.ra_lim if self.ra_lim is not None else 9.0 * math.pi * self.sigma_rho**2 / self.robot_area

    def label(self) -> str:
        lm = " +landmarks" if self.landmarks else ""
        if self.method == "ecla" and self.message_budget_per_min > 0:
            return f"ECLA-luft budget {self.message_budget_per_min:g}/min{lm}"
        if self.method == "ecla":
            return f"ECLA-luft R_A,lim={self.ra_limit():.3g}{lm}"
        return ("TCLA-luft" if self.method == "tcla" else "DR") + lm


@dataclass
class LuftReplayResult:
    config: LuftReplayConfig
    t: np.ndarray
    robots: tuple
    est: np.ndarray                  # (K, N, 3)
    P: np.ndarray                    # (K, N, 3, 3)
    truth: np.ndarray
    valid: np.ndarray
    groundtruth: Dict[int, np.ndarray]
    log: mg.MessageLog
    counts: Dict[str, int]           # fusion counters summed over robots, plus the replay's refusals
    updates: Dict[int, int] = field(default_factory=dict)   # cooperative corrections per robot

    def evaluated(self, robots=None):
        return [r for r in self.robots if r not in self.config.advanced] if robots is None else list(robots)

    def errors_at_groundtruth(self, robot):
        i = self.robots.index(robot)
        g = self.groundtruth[robot]
        m = (g[:, 0] >= self.t[0]) & (g[:, 0] <= self.t[-1])
        ex = np.interp(g[m, 0], self.t, self.est[:, i, 0]) - g[m, 1]
        ey = np.interp(g[m, 0], self.t, self.est[:, i, 1]) - g[m, 2]
        return np.hypot(ex, ey)

    def group_rmse(self, robots=None) -> float:
        """Position RMSE pooled over the ground-truth samples of the evaluated robots (default: the
        non-advanced ones)."""
        e = np.concatenate([self.errors_at_groundtruth(r) for r in self.evaluated(robots)])
        return float(np.sqrt(np.mean(e**2)))

    def nees_position(self, robots=None) -> float:
        vals = []
        for r in self.evaluated(robots):
            i = self.robots.index(r)
            e = self.est[:, i, :2] - self.truth[:, i, :2]
            Pxy = self.P[:, i, :2, :2]
            q = np.einsum("ki,kij,kj->k", e, np.linalg.inv(Pxy), e)
            vals.append(q[self.valid[:, i]])
        return float(np.mean(np.concatenate(vals)))

    def heading_rmse(self, robots=None) -> float:
        vals = []
        for r in self.evaluated(robots):
            i = self.robots.index(r)
            d = rel.wrap(self.est[:, i, 2] - self.truth[:, i, 2])
            vals.append(d[self.valid[:, i]])
        return float(np.sqrt(np.mean(np.concatenate(vals) ** 2)))

    def messages(self) -> int:
        return self.log.total_messages


class _Robot:
    def __init__(self, rid, x0, cfg):
        self.f = fl.LuftRobot(rid, np.asarray(x0, float), np.diag(cfg.P0), bound_third_party=cfg.third_party == "bound")
        self.v_global = np.zeros(3)
        self.odo_now = np.zeros(3)
        self.buffer: Dict[int, list] = {}     # neighbour -> [(t, rho, phi, odo pose at t)]
        self.pending: Optional[float] = None
        self.channels: Dict[int, list] = {}   # target -> [first state index of its (range, bearing) bias, last use]


def _own_pose_at(x, odo_then, odo_now):
    """Own pose at an observation's stamp and d(pose)/d(current pose) (3x3): x (-) own motion since."""
    p, dp_dth = back_propagate(x, odo_then, odo_now)
    M = np.eye(3)
    M[:2, 2] = dp_dth
    return p, M


def observation_rows(obs_pose, M_obs, target_xy, rho, phi, var_rho, var_phi):
    """One range/bearing observation of a target position: ``(nu, H_obs (2x3, w.r.t. the observer's
    current pose through M_obs), H_tgt (2x3 w.r.t. the target's pose; heading column zero), R)``."""
    h, H1, H2 = rel.own_rb_model(obs_pose, np.array([target_xy[0], target_xy[1], 0.0]))
    nu = np.array([rho - h[0], float(rel.wrap(phi - h[1]))])
    return nu, H1 @ M_obs, H2, np.diag([var_rho, var_phi])


class LuftReplay:
    """The replay engine (see the module docstring).  ``run()`` returns a :class:`LuftReplayResult`."""

    def __init__(self, data: mc.MrclamDataset, cfg: LuftReplayConfig, landmark_map=None):
        self.cfg = cfg
        self.robots = robots = tuple(sorted(data.robots))
        self.col = {r: i for i, r in enumerate(robots)}
        t0 = data.t0
        first_odo = max(float(r.odometry[0, 0]) for r in data.robots.values()) - t0
        t_end = min(min(float(r.odometry[-1, 0]), float(r.groundtruth[-1, 0])) for r in data.robots.values()) - t0
        t_end = min(t_end, first_odo + cfg.duration)
        self.t = tg = np.arange(first_odo, t_end + 1e-9, cfg.Ts)
        K = len(tg)
        self.truth = np.zeros((K, len(robots), 3))
        self.valid = np.zeros((K, len(robots)), dtype=bool)
        self.groundtruth = {}
        for r in robots:
            g = data.robots[r].groundtruth
            self.truth[:, self.col[r]], self.valid[:, self.col[r]] = mc.groundtruth_on_grid(g, tg + t0)
            self.groundtruth[r] = np.column_stack([g[:, 0] - t0, g[:, 1], g[:, 2]])
        # global poses, one seeded generator in step order
        rng = np.random.default_rng(cfg.seed)
        self.gstride = max(1, int(round(1.0 / (cfg.global_rate * cfg.Ts)))) if cfg.global_rate > 0 else 0
        gsig = np.asarray(cfg.global_sigma, float)
        self.Rg = np.diag(gsig**2)
        self.global_z = {}
        for k in range(self.gstride, K if self.gstride else 0, self.gstride or 1):
            for r in cfg.advanced:
                if r in self.col:
                    self.global_z[(k, r)] = (self.truth[k, self.col[r]] + gsig * rng.standard_normal(3)
                                             if self.valid[k, self.col[r]] else None)
        # the commanded speeds, corrected by the speed-scale error measured on the advanced robots' fixes
        self.speed_scale = self.measured_speed_scale(data) if cfg.speed_scale is None else cfg.speed_scale
        odom = {}
        for r in robots:
            o = odom[r] = data.robots[r].odometry.copy()
            o[:, 1] *= 1.0 + self.speed_scale
        self.vel = {r: mc.step_average_velocity(odom[r], tg + t0) for r in robots}
        self.inc = {r: mc.odometry_increments(odom[r], tg + t0) for r in robots}
        self.vel_list = {r: self.vel[r].tolist() for r in robots}     # python floats: the step loop's fast path
        self.inc_list = {r: self.inc[r].tolist() for r in robots}
        self.refused = {"beyond_D_r": 0, "self": 0, "gated_landmark": 0, "no_global": 0,
                        "unknown_landmark": 0, "bad_measurement": 0}
        if cfg.landmarks:
            self.lmap = landmark_map if landmark_map is not None else lmk.load_landmarks(data.path)
        else:
            self.lmap = None
        # observations binned per step: step k gets t in (t_{k-1}, t_k]
        self.rob_obs: Dict[int, list] = {}
        self.lm_obs: Dict[int, list] = {}
        stamps = {r: [] for r in robots}
        last: Dict[tuple, float] = {}
        for r in robots:
            meas = data.robots[r].measurements
            if self.lmap is not None:
                lm_rows, counts = lmk.landmark_observations(meas, self.lmap, robots)
                for key, n in counts.items():
                    self.refused[key] += n
            else:
                lm_rows = np.zeros((0, 4))
            rows_all = sorted([(tuple(row), False) for row in meas if int(row[1]) in self.col] +
                              [(tuple(row), True) for row in lm_rows])
            for (t, s, rho, phi), is_lm in rows_all:
                s = int(s)
                if not is_lm and s == r:
                    self.refused["self"] += 1
                    continue
                if not (0.0 < rho <= cfg.max_range):
                    self.refused["beyond_D_r"] += 1
                    continue
                rho = rho / cfg.range_scale
                k = int(math.ceil((t - t0 - cfg.Ts * 1e-9 - tg[0]) / cfg.Ts)) if K else -1
                if cfg.min_interval > 0:
                    if t - t0 - last.get((r, s), -math.inf) < cfg.min_interval:
                        continue
                    last[(r, s)] = t - t0
                if 1 <= k < K:
                    (self.lm_obs if is_lm else self.rob_obs).setdefault(k, []).append(
                        (r, s, float(rho), float(phi), float(t - t0)))
                    stamps[r].append(float(t - t0))
        # odometry-only poses at the grid times and at the observation stamps
        self.odo_grid, self.odo_at = {}, {}
        for r in robots:
            td = np.unique(np.array(stamps[r], dtype=float))
            tq = np.union1d(tg, td)
            X = mc.integrate_odometry(odom[r], tq + t0)
            self.odo_grid[r] = X[np.searchsorted(tq, tg)]
            for tt, xx in zip(td, X[np.searchsorted(tq, td)]):
                self.odo_at[(r, float(tt))] = xx
        # initial poses: ground truth at the grid start
        self.x0 = {r: self.truth[0, self.col[r]].copy() for r in robots}
        self.vr, self.vp = cfg.sigma_rho**2, cfg.sigma_phi**2
        lr = cfg.sigma_rho if cfg.landmark_sigma_rho is None else cfg.landmark_sigma_rho
        lp = cfg.sigma_phi if cfg.landmark_sigma_phi is None else cfg.landmark_sigma_phi
        self.lvr, self.lvp = lr**2, lp**2
        self.landmark_camera = cfg.landmark_camera or lmf.LandmarkCamera.from_priors(lr, lp, cfg.max_range)
        self.may_fuse = {r: r not in cfg.advanced for r in robots}
        self.bias_a = math.exp(-cfg.Ts / cfg.bias_tau)
        self.ra_lim = cfg.ra_limit()
        self.budget = None                 # ECLA's GroupBudget (run)
        self.q_p_dt = np.diag(cfg.odometry.q_p) * cfg.Ts
        self.odo_interp: Dict[tuple, np.ndarray] = {}
        self.channel_count: Dict[tuple, tuple] = {}   # (observer, target) -> (weighted count, last stamp)

    def measured_speed_scale(self, data) -> float:
        """The advanced robots' speed-scale error from their own noisy global fixes (the fixes, not the
        ground truth, :func:`speed_scale_error` pooled by distance); 0 without an advanced robot."""
        num = den = 0.0
        for r in self.cfg.advanced:
            if r not in self.col:
                continue
            ks = sorted(k for (k, rr), z in self.global_z.items() if rr == r and z is not None)
            if len(ks) < 3:
                continue
            fixes = np.array([[self.t[k] + data.t0, *self.global_z[(k, r)]] for k in ks])
            odo = data.robots[r].odometry
            dist = float(np.sum(np.abs(mc.step_average_velocity(odo, fixes[:, 0])[1:, 0]
                                       * np.diff(fixes[:, 0]))))
            num += speed_scale_error(odo, fixes, window=1.0 / self.cfg.global_rate) * dist
            den += dist
        return num / den if den > 0 else 0.0

    # -- phases --------------------------------------------------------------------------------------

    def _predict(self, R, k):
        cfg = self.cfg
        od, Ts = cfg.odometry, cfg.Ts
        qp = self.q_p_dt
        t = float(self.t[k])
        for r in self.robots:
            a = R[r]
            v, w = self.vel_list[r][k]
            x = a.f.x
            Fp, Apv = differential.pose_jacobians(x, (v, w), Ts)
            # Q: OdometryEKF.predict (5.42) from P = 0, i.e. Apv Sigma_v Apv^T + q_p dt, symmetrized
            if math.isfinite(v) and math.isfinite(w):
                sv = od.a_v * abs(v) + od.b_v
                sw = od.a_w * abs(w) + od.b_w
                Pn = Apv @ np.diag([sv * sv / Ts, sw * sw / Ts]) @ Apv.T + qp
                Qp = 0.5 * (Pn + Pn.T)
            else:
                Qp = np.zeros((3, 3))
            n = len(x)
            if n == 3:
                a.f.predict_fast(Fp, Qp, rel.compose(x, self.inc_list[r][k]))
            else:
                F, Q = np.eye(n), np.zeros((n, n))
                F[:3, :3], Q[:3, :3] = Fp, Qp
                x_new = x.copy()
                x_new[:3] = rel.compose(x[:3], self.inc_list[r][k])
                for s, (i0, _) in a.channels.items():
                    var = self._bias_var(s)
                    F[i0:i0 + 2, i0:i0 + 2] *= self.bias_a
                    Q[i0:i0 + 2, i0:i0 + 2] = np.diag(var) * (1.0 - self.bias_a**2)
                    x_new[i0:i0 + 2] *= self.bias_a
                a.f.predict_fast(F, Q, x_new)
            if a.channels:
                self._drop_channels(a, t)
            a.odo_now = self.odo_grid[r][k]
            th = a.f.x[2]
            a.v_global = np.array([v * math.cos(th), v * math.sin(th), w])

    # -- correlated camera errors: one (range, bearing) bias state per (observer, target) channel ----

    def _bias_var(self, s):
        c = self.cfg.bias_fraction
        return c * np.array([self.lvr, self.lvp] if self.lmap is not None and s in self.lmap else [self.vr, self.vp])

    def _white(self, s):
        """The white part of the camera noise of channel s (variances)."""
        f = 1.0 - self.cfg.bias_fraction
        return f * np.array([self.lvr, self.lvp] if self.lmap is not None and s in self.lmap else [self.vr, self.vp])

    def _channel(self, a: _Robot, s, t):
        """State index of the bias of a's observations of s (created at zero with its prior)."""
        ch = a.channels.get(s)
        if ch is None:
            i0 = a.f.add_states(np.zeros(2), np.diag(self._bias_var(s)))[0]
            ch = a.channels[s] = [i0, t]
        ch[1] = t
        return ch[0]

    def _drop_channels(self, a: _Robot, t):
        """Marginalize biases not used for 3 correlation times (they are then ~independent of the rest)."""
        old = [s for s, (_, last) in a.channels.items() if t - last > 3.0 * self.cfg.bias_tau]
        for s in old:
            i0 = a.channels.pop(s)[0]
            a.f.remove_states([i0, i0 + 1])
            for ch in a.channels.values():
                if ch[0] > i0:
                    ch[0] -= 2

    def observation_scale(self, r, s, t):
        """``bias_model="inflate"``: the variance factor of the observer r's next observation of s,
        ``1 + c n`` with ``n = sum_j exp(-(t - t_j)/T)`` over its earlier observations of s.  With errors
        ``bias (share c, correlation time T) + white``, the information fused per correlation time then
        stays near one observation of the bias, however often the camera reports."""
        c, T = self.cfg.bias_fraction, self.cfg.bias_tau
        last = self.channel_count.get((r, s))
        n = 0.0 if last is None else last[0] * math.exp(-(t - last[1]) / T)
        self.channel_count[(r, s)] = (n + 1.0, t)
        return 1.0 + c * n

    def _embed(self, a: _Robot, s, H3, t, var_rho, var_phi):
        """Rows over a's whole state: the pose columns and, with the bias model, the channel's bias."""
        if self.cfg.bias_fraction <= 0:
            return H3, np.diag([var_rho, var_phi])
        if self.cfg.bias_model == "inflate":
            n = len(a.f.x)
            H = np.zeros((2, n))
            H[:, :3] = H3
            return H, np.diag([var_rho, var_phi]) * self.observation_scale(a.f.id, s, t)
        i0 = self._channel(a, s, t)
        H = np.zeros((2, len(a.f.x)))
        H[:, :3] = H3
        H[:, i0:i0 + 2] = np.eye(2)
        return H, np.diag([var_rho, var_phi]) * (1.0 - self.cfg.bias_fraction)

    def _global(self, R, k):
        for r, z in due_global_fixes(self, k, self.refused):
            f = R[r].f
            nu = z - f.x[:3]
            nu[2] = float(rel.wrap(nu[2]))
            H = np.zeros((3, len(f.x)))
            H[:, :3] = np.eye(3)
            f.absolute_update(nu, H, self.Rg)

    def _landmarks(self, R, k):
        """Landmark observations of step k (:mod:`~evloc_drake.estimation.landmark_fusion`): range sd
        growing with range, chi-square outliers refused and counted (``gated_landmark``), the camera's
        shared error inflated per robot (``bias_model="inflate"``) or a bias state per landmark."""
        cam = self.landmark_camera
        for (r, s, rho, phi, tm) in self.lm_obs.get(k, []):
            a = R[r]
            p, M = _own_pose_at(a.f.x, self.odo_at[(r, tm)], a.odo_now)
            try:
                nu, H, Rm, (vr, vp) = lmf.landmark_terms(p, M, self.lmap.position(s), self.lmap.covariance(s),
                                                         rho, phi, cam, len(a.f.x))
            except ValueError:
                self.refused["bad_measurement"] += 1
                continue
            if lmf.is_outlier(nu, H, a.f.P, Rm, cam.gate):
                self.refused["gated_landmark"] += 1
                continue
            if self.cfg.bias_fraction > 0 and self.cfg.bias_model == "state":
                Hn, Rw = self._embed(a, s, H[:, :3], tm, vr, vp)
                Rm = Rm - np.diag([vr, vp]) + Rw
                nu = nu - Hn[:, 3:] @ a.f.x[3:]
                H = Hn
            elif self.cfg.bias_fraction > 0:
                Rm = Rm + np.diag([vr, vp]) * (self.observation_scale(r, lmf.CAMERA_CHANNEL, tm) - 1.0)
            a.f.absolute_update(nu, H, Rm)

    def _limit(self, t) -> float:
        """ECLA's R_A,lim in force: the group budget's shared one, or the fixed one."""
        return self.budget.ra_lim(t) if self.budget is not None else self.ra_lim

    def _send(self, log, t, a: _Robot, b: _Robot, kind):
        """a -> b: the pose message plus factor fields; returns what b receives."""
        if self.budget is not None:
            self.budget.spend(t)
        self.known_ra[(b.f.id, a.f.id)] = self._ra(a)
        m = a.f.outgoing(b.f.id)
        size = LUFT_WIRE_SIZE + (fl.BOUND_EXTRA_BYTES if self.cfg.third_party == "bound" else 0)
        log.tx(t, a.f.id, b.f.id, kind, size)
        log.rx(t, b.f.id, a.f.id, kind, size)
        return m, a.f.pose().copy(), a.f.pose_cov().copy(), a.v_global.copy()

    def _rows_own(self, a: _Robot, s, obs, peer_pose, peer_v, t):
        """a's observations of the peer s as row groups (the peer's pose shifted to each stamp), and per
        group a function of (a's state, the peer's pose) that evaluates it again (iterated EKF; None with
        bias states)."""
        groups, fns = [], []
        for (tm, rho, phi, odo_then) in obs:
            def rows(x_own, x_peer, tm=tm, rho=rho, phi=phi, odo_then=odo_then):
                p, M = _own_pose_at(x_own, odo_then, a.odo_now)
                q = x_peer[:2] + peer_v[:2] * (tm - t)
                if np.hypot(*(q - p[:2])) < 1e-3:
                    raise ValueError("observer on the target")
                nu, H3, Hj, _ = observation_rows(p, M, q, rho, phi, self.vr, self.vp)
                H = np.zeros((2, len(x_own)))
                H[:, :3] = H3
                return nu, H, Hj
            try:
                nu, H3, Hj = rows(a.f.x, peer_pose)
            except ValueError:
                continue
            H, Rw = self._embed(a, s, H3[:, :3], tm, self.vr, self.vp)
            if H.shape[1] > 3:
                nu = nu - H[:, 3:] @ a.f.x[3:]
            R = Rw + self._align_cov(Hj, tm - t)
            groups.append((nu, H, Hj, R))
            fns.append(None if H.shape[1] > 3 else (lambda xi, xj, f=rows, R=R: (*f(xi, xj), R)))
        return groups, fns

    def _rows_of_observer(self, b: _Robot, obs, obs_pose, obs_v, t, obs_id):
        """Rows for b fusing the observer's observations of b (the observer's pose shifted to each
        stamp, b's own pose referred to it through b's odometry), and their functions (as _rows_own)."""
        groups, fns = [], []
        for (tm, rho, phi, _) in obs:
            def rows(x_own, x_peer, tm=tm, rho=rho, phi=phi):
                po = x_peer + obs_v * (tm - t)
                q, M = _own_pose_at(x_own, self.odo_at_time(b, tm), b.odo_now)
                if np.hypot(*(q[:2] - po[:2])) < 1e-3:
                    raise ValueError("observer on the target")
                h, H1, H2 = rel.own_rb_model(po, q)
                nu = np.array([rho - h[0], float(rel.wrap(phi - h[1]))])
                H = np.zeros((2, len(x_own)))
                H[:, :3] = H2 @ M
                return nu, H, H1
            try:
                nu, H, H1 = rows(b.f.x, obs_pose)
            except ValueError:
                continue
            scale = (self.observation_scale(obs_id, b.f.id, tm)
                     if self.cfg.bias_fraction > 0 and self.cfg.bias_model == "inflate" else 1.0)
            R = np.diag([self.vr, self.vp]) * scale + self._align_cov(H1, tm - t)
            groups.append((nu, H, H1, R))
            fns.append(None if len(b.f.x) > 3 else (lambda xi, xj, f=rows, R=R: (*f(xi, xj), R)))
        return groups, fns

    def _align_cov(self, H_moved, dt):
        """Noise of shifting a message pose by its velocity over dt: std align_acc dt^2 / 2 per axis."""
        sa = 0.5 * self.cfg.align_acc * dt * dt
        return (H_moved[:, :2] @ H_moved[:, :2].T) * sa * sa

    def _push(self, log, t, a: _Robot, b: _Robot, obs, counts):
        """Altruistic push (principle 8): a sends its state and its latest observation of b; b fuses it if
        its own event is active, else only keeps the books.  The observation is then used up."""
        m, pose_a, P_a, v_a = self._send(log, t, a, b, mg.PUSH)
        groups, fns = [], []
        if self.may_fuse[b.f.id] and self._ra(b) > self._limit(t):
            groups, fns = self._rows_of_observer(b, obs, pose_a, v_a, t, a.f.id)
        st, _ = b.f.receive(m, pose_a, P_a, groups or None, gate=self.cfg.gate, **self._iekf(fns))
        counts["push_" + st] = counts.get("push_" + st, 0) + 1
        return bool(groups) and st == fl.OK

    def odo_at_time(self, b: _Robot, tm):
        key = (b.f.id, tm)
        if key in self.odo_at:
            return self.odo_at[key]
        got = self.odo_interp.get(key)
        if got is None:                      # interpolated on the grid once per (robot, stamp)
            og = self.odo_grid[b.f.id]
            got = self.odo_interp[key] = np.array([np.interp(tm, self.t, og[:, c]) for c in range(3)])
        return got

    def _exchange(self, log, t, a: _Robot, b: _Robot, obs_ab, obs_ba, counts):
        """a requests b.  ``obs_ab``: a's observations of b to fuse; ``obs_ba``: b's own observations of a
        that b fuses with a's request (ECLA responder).  TCLA with ``fuser="uncertain"``: b fuses a's
        observations itself when it is the more uncertain one."""
        cfg = self.cfg
        m, pose_a, P_a, v_a = self._send(log, t, a, b, mg.REQUEST)
        b_takes = (cfg.fuser == "uncertain" and obs_ab and self.may_fuse[b.f.id]
                   and np.trace(b.f.pose_cov()[:2, :2]) > np.trace(P_a[:2, :2]))
        groups_b, fns_b = [], []
        if b_takes:
            g, f = self._rows_of_observer(b, obs_ab, pose_a, v_a, t, a.f.id)
            groups_b += g
            fns_b += f
        if obs_ba and self.may_fuse[b.f.id]:
            g, f = self._rows_own(b, a.f.id, obs_ba, pose_a, v_a, t)
            groups_b += g
            fns_b += f
        st, _ = b.f.receive(m, pose_a, P_a, groups_b or None, gate=cfg.gate, **self._iekf(fns_b))
        counts[st] = counts.get(st, 0) + 1
        skip = cfg.method == "ecla" if cfg.reply_only_if_informative is None else cfg.reply_only_if_informative
        if skip and b_takes and cfg.fuser != "joint":
            # b fused the observations itself: a has nothing to fuse, and the pair's cross term is b's
            # factor with a's identity (one-sided update), so a reply would carry no information
            counts["reply_skipped"] = counts.get("reply_skipped", 0) + 1
            return
        m, pose_b, P_b, v_b = self._send(log, t, b, a, mg.REPLY)
        groups_a, fns_a = (([], []) if (b_takes or not self.may_fuse[a.f.id])
                           else self._rows_own(a, b.f.id, obs_ab, pose_b, v_b, t))
        joint = cfg.fuser == "joint" and self.may_fuse[b.f.id]
        st, _ = a.f.receive(m, pose_b, P_b, groups_a or None, gate=cfg.gate, peer_update=joint,
                            **({} if joint else self._iekf(fns_a)))
        counts[st] = counts.get(st, 0) + 1
        if joint and a.f.peer_result is not None:
            # the third message: b's half of the joint update (pose and covariance, the 79-byte layout)
            if self.budget is not None:
                self.budget.spend(t)
            log.tx(t, a.f.id, b.f.id, mg.PUSH, mg.WIRE_SIZE)
            log.rx(t, b.f.id, a.f.id, mg.PUSH, mg.WIRE_SIZE)
            st = b.f.apply_peer_result(a.f.id, *a.f.peer_result)
            counts["result_" + st] = counts.get("result_" + st, 0) + 1

    def _iekf(self, fns):
        """Iterated-EKF arguments for receive (none when a group cannot be evaluated again)."""
        if self.cfg.iterations <= 1 or not fns or any(f is None for f in fns):
            return {}
        return dict(relinearize=list(fns), iterations=self.cfg.iterations)

    def _ra(self, a: _Robot):
        return events.area_ratio(a.f.pose_cov()[:2, :2], self.cfg.robot_area)

    def run(self) -> LuftReplayResult:
        cfg = self.cfg
        self.channel_count = {}
        self.known_ra = {}
        B = cfg.message_budget_per_min
        self.budget = GroupBudget(B, self.ra_lim) if cfg.method == "ecla" and B > 0 else None
        R = {r: _Robot(r, self.x0[r], cfg) for r in self.robots}
        log = mg.MessageLog(self.robots, keep_entries=self.budget is not None)   # send times: the budget's check
        K, N = len(self.t), len(self.robots)
        est = np.zeros((K, N, 3))
        Ps = np.zeros((K, N, 3, 3))
        counts: Dict[str, int] = {}
        keep_s = max(cfg.ecla_window, cfg.ecla_defer) + cfg.Ts
        last_push: Dict[tuple, float] = {}
        known_ra = self.known_ra          # (robot, peer) -> peer's R_A in its last message to robot
        for k in range(K):
            t = float(self.t[k])
            if k > 0:
                self._predict(R, k)
            self._global(R, k)
            if self.lmap is not None:
                self._landmarks(R, k)
            seen: Dict[int, Dict[int, list]] = {}
            for (r, s, rho, phi, tm) in self.rob_obs.get(k, []):
                seen.setdefault(r, {}).setdefault(s, []).append((tm, rho, phi, self.odo_at[(r, tm)]))
            if cfg.method == "tcla":
                for r in sorted(seen):
                    for s in sorted(seen[r]):
                        self._exchange(log, t, R[r], R[s], seen[r][s], [], counts)
            elif cfg.method == "ecla":
                for r in self.robots:
                    a = R[r]
                    for s, obs in seen.get(r, {}).items():
                        a.buffer.setdefault(s, []).extend(obs)
                    for s in list(a.buffer):
                        a.buffer[s] = [o for o in a.buffer[s] if t - o[0] <= keep_s]
                        if not a.buffer[s]:
                            del a.buffer[s]
                for r in self.robots:
                    a = R[r]
                    if not self.may_fuse[r]:
                        continue
                    if (a.pending is None and r in seen and self._ra(a) > self._limit(t)
                            and (self.budget is None
                                 or self.budget.admit(t, self._ra(a), len(a.buffer) if cfg.ecla_peers == "all" else 1))):
                        a.pending = t + cfg.ecla_defer
                    if a.pending is None or t < a.pending - 1e-9:
                        continue
                    a.pending = None
                    peers = sorted(a.buffer)
                    if cfg.ecla_peers != "all" and peers:
                        # Alg. 14: the neighbour with the lowest R_A (as last heard; unknown ones last)
                        peers = [min(peers, key=lambda s: (known_ra.get((r, s), math.inf), s))]
                        if cfg.ecla_peers == "better" and known_ra.get((r, peers[0]), 0.0) >= self._ra(a):
                            peers = []        # it knows its position no better than we do (unknown: ask)
                    for s in peers:
                        if self.budget is not None and not self.budget.pair(t):
                            continue                  # the group budget's 60-s window: no room for this pair
                        b = R[s]
                        obs = [o for o in a.buffer.pop(s) if t - o[0] <= cfg.ecla_window + cfg.Ts]
                        obs_ba = []
                        if cfg.use_requests and self.may_fuse[s] and (cfg.responder_fuses == "always"
                                                                       or self._ra(b) > self._limit(t)):
                            obs_ba = [o for o in b.buffer.pop(r, []) if t - o[0] <= cfg.ecla_window + cfg.Ts]
                        self._exchange(log, t, a, b, obs, obs_ba, counts)
                if cfg.altruistic_interval > 0:
                    for r in sorted(seen):
                        a = R[r]
                        for s in sorted(seen[r]):
                            if s not in a.buffer or t - last_push.get((r, s), -math.inf) < cfg.altruistic_interval:
                                continue
                            if cfg.push_only_if_needed and push_unneeded(known_ra.get((r, s)), self._limit(t)):
                                continue
                            if self.budget is not None and not self.budget.push_allowed(t):
                                continue
                            last_push[(r, s)] = t
                            latest = a.buffer[s][-1]
                            if self._push(log, t, a, R[s], [latest], counts):
                                a.buffer[s].remove(latest)
                                if not a.buffer[s]:
                                    del a.buffer[s]
            for r in self.robots:
                est[k, self.col[r]] = R[r].f.x[:3]
                Ps[k, self.col[r]] = R[r].f.P[:3, :3]
        total = dict(self.refused)
        for r in self.robots:
            for c, n in R[r].f.counts.items():
                total[c] = total.get(c, 0) + n
        total.update({f"status_{k}": v for k, v in counts.items()})
        updates = {r: R[r].f.counts["fused"] for r in self.robots}
        return LuftReplayResult(cfg, self.t, self.robots, est, Ps, self.truth, self.valid, self.groundtruth,
                                log, total, updates)


def replay(data: mc.MrclamDataset, cfg: LuftReplayConfig) -> LuftReplayResult:
    return LuftReplay(data, cfg).run()


# ---------------------------------------------------------------------------------------------------
# the replay's ``fusion="luft"`` (estimation.mrclam_replay.ReplayConfig)
# ---------------------------------------------------------------------------------------------------

def config_from(cfg) -> LuftReplayConfig:
    """The :class:`LuftReplayConfig` of a ``mrclam_replay.ReplayConfig`` with ``fusion="luft"`` (its
    common fields; pushes off when ``altruistic="off"``).  ``command_lag`` and ``t_start`` are not
    supported (ConfigError)."""
    from evloc_drake.validation import ConfigError
    if cfg.command_lag != 0.0 or cfg.t_start is not None or not cfg.end_at_groundtruth:
        raise ConfigError("fusion = 'luft' replays from every robot's odometry start to the end of the ground "
                          "truth, without command_lag")
    return LuftReplayConfig(
        method=cfg.method, landmarks=cfg.landmarks, advanced=tuple(cfg.advanced), ra_lim=cfg.ra_lim,
        robot_area=cfg.robot_area, ecla_window=cfg.ecla_window, ecla_defer=cfg.ecla_defer,
        use_requests=cfg.use_requests,
        altruistic_interval=0.0 if cfg.altruistic == "off" else cfg.altruistic_interval,
        align_acc=cfg.align_acc, Ts=cfg.Ts, max_range=cfg.max_range, gate=cfg.gate, global_rate=cfg.global_rate,
        global_sigma=tuple(cfg.global_sigma), sigma_rho=cfg.sigma_rho, sigma_phi=cfg.sigma_phi,
        odometry=mrclam_luft_odometry() if cfg.luft_odometry is None else cfg.luft_odometry,
        P0=tuple(cfg.P0), duration=cfg.duration, seed=cfg.seed,
        message_budget_per_min=cfg.message_budget_per_min if cfg.method == "ecla" else 0.0)


def replay_as_result(data: mc.MrclamDataset, cfg):
    """Run :class:`LuftReplay` for a ``mrclam_replay.ReplayConfig`` and return a ``ReplayResult`` (same
    metrics as the other rows of the MRCLAM benchmarks)."""
    from evloc_drake.estimation import mrclam_replay as rp
    r = LuftReplay(data, config_from(cfg)).run()
    refused = {k: v for k, v in r.counts.items() if k not in ("fused", "absorbed") and not k.startswith("status_")}
    return rp.ReplayResult(cfg, r.t, r.robots, r.est, r.P, r.truth, r.valid, r.log, r.updates, refused, {},
                           r.groundtruth)
