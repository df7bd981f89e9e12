"""Cooperative localization updates: TCLA (thesis Alg. 13), ECLA (Alg. 14), covariance intersection.

numpy only.  Every function works on a robot's filter state ``(x, P)`` with the pose at
``idx = (i_x, i_y, i_theta)`` (the ``pose_index`` of a ``FilterKernel``), so the cooperative stage can
be appended to any local filter of chs. 5/6 (thesis L12087-12116).

- :func:`tcla_update` -- Alg. 13: every step, all detected neighbours, one stacked EKF correction of
  the whole state with the range/bearing rows (7.1) of every neighbour (own measurement and/or the
  neighbour's measurement of us), the neighbour pose covariance folded into R (spec §2.6.1).
- :func:`ecla_update` -- Alg. 14: sequential 3-state (pose-block, cascade-reduced, Alg. 6 style)
  corrections with the relative pose measurements z_r of (7.2)-(7.4) and R_r of (7.6)-(7.9).
  ``fusion="ci"`` replaces each Kalman correction by covariance intersection, because the
  neighbour's pose is correlated with ours once information has been exchanged (ECLA as written
  double-counts it).  ``model="rb"`` uses the (7.1) range/bearing rows one neighbour at a time instead.
- :func:`select_measurements` -- §2.6.3: keep the best (lowest R_r score), discard far/imprecise ones.
- :class:`CooperativeTrigger` -- when a robot initiates an exchange: R_A > R_A,lim (6.7), and the other
  events of §1.3.5 (E4 new neighbour, E5 N_D >= N_D,min, E7 travelled distance).
- :func:`nees` -- normalised estimation error squared.
- :class:`OdometryEKF` -- a pose-only local filter driven by measured (v, w) ((3.11) with the (5.42)
  covariance), used for data sets whose robots only log odometry (MRCLAM).
- :func:`pose_correct` -- a Kalman pose correction with the angle innovation wrapped (global pose of an
  advanced robot, G_RA).

Bad input (NaN anywhere, non-positive-definite innovation covariance) is refused: the functions return
the state unchanged and a status string, never raise inside a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Optional, Sequence

import numpy as np

from evloc_drake.estimation import events
from evloc_drake.models import differential
from evloc_drake.models import relative as rel

POSE = (0, 1, 2)

#: chi-square 95 % bounds for NEES checks, by dimension
CHI2_95 = {1: 3.841, 2: 5.991, 3: 7.815}

OK = "ok"
REFUSED_NAN = "nan"
REFUSED_SINGULAR = "singular"
REFUSED_NONE = "no_measurement"
REFUSED_GATE = "gated"


# ---------------------------------------------------------------------------------------------------
# data carried between robots
# ---------------------------------------------------------------------------------------------------

@dataclass
class NeighbourInfo:
    """The information i_R received from neighbour ``sender`` (thesis §7.1.2 principle 2)."""

    sender: int
    pose: np.ndarray                    # (3,) estimated pose L_R
    P: np.ndarray                       # (3, 3) pose covariance P_R,p
    rho_nb: float = math.nan            # M_R,r: the neighbour's range to us (nan = it does not see us)
    phi_nb: float = math.nan            # ... and bearing to us, in its frame
    v_global: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (x_dot, y_dot, theta_dot)
    stamp: float = 0.0                  # time the pose refers to
    reply_time: float = 0.0             # time the neighbour took to answer

    @property
    def sees_us(self) -> bool:
        return math.isfinite(self.rho_nb) and math.isfinite(self.phi_nb)


@dataclass
class Detection:
    """Own relative measurement M_r of neighbour ``target``: range and bearing (7.1)."""

    target: int
    rho: float
    phi: float


def time_align(info: NeighbourInfo, t_now: float) -> np.ndarray:
    """Shift the neighbour pose to ``t_now`` with its global-frame velocities (spec §2.6.5, by analogy
    with (8.1)): ``L2 += v_W (t_now - stamp)``.  Returns a new pose."""
    dt = float(t_now - info.stamp)
    return np.asarray(info.pose, dtype=float) + np.asarray(info.v_global, dtype=float) * dt


def _theta_rows(H3):
    """Rows of a pose measurement matrix that measure the heading alone (their innovation is an angle)."""
    return np.nonzero((H3[:, 2] != 0) & (H3[:, 0] == 0) & (H3[:, 1] == 0))[0]


def _finite(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in arrays)


# ---------------------------------------------------------------------------------------------------
# Kalman pose corrections
# ---------------------------------------------------------------------------------------------------

def _innovation(z, H3, xp, wrap_theta=True):
    """nu = z - H3 x_p, the rows that measure theta wrapped to (-pi, pi] if ``wrap_theta``."""
    nu = z - H3 @ xp
    if wrap_theta:
        th_rows = _theta_rows(H3)
        nu[th_rows] = rel.wrap(nu[th_rows])
    return nu


def pose_correct(x, P, z, H3, R, idx=POSE, wrap_theta=True, block_only=False, gate=math.inf):
    """Kalman correction of the pose rows with ``z = H3 x_p + noise`` (H3 is m x 3 over the pose).

    ``block_only=False``: EKF on the whole state (H padded with zeros), so velocities and cross terms
    follow (Alg. 9 / Alg. 13 style).  ``block_only=True``: cascade-reduced (Alg. 6/10, Alg. 14): only
    ``x_p`` and ``P_p`` change.  The theta innovation is wrapped when H3 has a theta row.
    Returns ``(x, P, status, nis)`` where nis = nu^T S^-1 nu (nan when refused).
    """
    z, H3, R = np.asarray(z, dtype=float), np.asarray(H3, dtype=float), np.asarray(R, dtype=float)
    if not _finite(z, R, x, P):
        return x, P, REFUSED_NAN, math.nan
    idx = list(idx)
    xp = x[idx]
    nu = _innovation(z, H3, xp, wrap_theta)
    if block_only:
        Pp = P[np.ix_(idx, idx)]
        HP = H3 @ Pp
    else:
        H = np.zeros((H3.shape[0], x.shape[0]))
        H[:, idx] = H3
        HP = H @ P
        Hfull = H
    S = HP @ (H3.T if block_only else Hfull.T) + R
    S = 0.5 * (S + S.T)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return x, P, REFUSED_SINGULAR, math.nan
    Kt = np.linalg.solve(S, HP)
    w = np.linalg.solve(L, nu)
    nis = float(w @ w)
    if nis > gate * len(z):
        return x, P, REFUSED_GATE, nis
    x = x.copy()
    P = P.copy()
    if block_only:
        x[idx] = xp + Kt.T @ nu
        Pp_new = Pp - Kt.T @ HP
        P[np.ix_(idx, idx)] = 0.5 * (Pp_new + Pp_new.T)
    else:
        x = x + Kt.T @ nu
        P = P - Kt.T @ HP
        P = 0.5 * (P + P.T)
    x[idx[2]] = float(rel.wrap(x[idx[2]]))
    return x, P, OK, nis


def ci_correct(x, P, z, H3, R, idx=POSE, wrap_theta=True, iters=24):
    """Covariance-intersection correction of the pose block (beyond the thesis).

    CI fuses two estimates with unknown correlation: ``P+^-1 = w P^-1 + (1-w) H^T R^-1 H``, which for
    a partial observation H equals a Kalman update with ``P/w`` and ``R/(1-w)``.  ``w`` in (0, 1) is
    chosen by golden-section search to minimise det(P_p+).  Consistent whatever the correlation
    between our estimate and the neighbour's (which received our information earlier).
    Only the pose block is changed (cascade-reduced, like ECLA).  Returns ``(x, P, status, w)``.
    """
    z, H3, R = np.asarray(z, dtype=float), np.asarray(H3, dtype=float), np.asarray(R, dtype=float)
    if not _finite(z, R, x, P):
        return x, P, REFUSED_NAN, math.nan
    idx = list(idx)
    xp = x[idx]
    Pp = P[np.ix_(idx, idx)]
    nu = _innovation(z, H3, xp, wrap_theta)

    def fuse(w):
        P1 = Pp / w
        S = H3 @ P1 @ H3.T + R / (1.0 - w)
        HP = H3 @ P1
        Kt = np.linalg.solve(S, HP)
        Pn = P1 - Kt.T @ HP
        return Kt, 0.5 * (Pn + Pn.T)

    def cost(w):
        try:
            return np.linalg.det(fuse(w)[1])
        except np.linalg.LinAlgError:
            return math.inf

    lo, hi = 1e-3, 1.0 - 1e-3
    g = 0.5 * (math.sqrt(5.0) - 1.0)
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    for _ in range(iters):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    w = 0.5 * (lo + hi)
    try:
        Kt, Pn = fuse(w)
    except np.linalg.LinAlgError:
        return x, P, REFUSED_SINGULAR, math.nan
    if not np.isfinite(Pn).all() or np.linalg.det(Pn) > np.linalg.det(Pp) * (1 + 1e-9):
        return x, P, OK, 1.0  # measurement carries no information worth fusing: keep the prior
    x = x.copy()
    P = P.copy()
    x[idx] = xp + Kt.T @ nu
    x[idx[2]] = float(rel.wrap(x[idx[2]]))
    P[np.ix_(idx, idx)] = Pn
    return x, P, OK, w


def kalman_fusion(x, P, z, H3, R, idx=POSE, wrap_theta=True):
    """Relative-stage fusion kernel ``"kf"``: Kalman correction of the pose block only (cascade-reduced,
    Alg. 6/10 and Alg. 14, L12338-12341).  Returns ``(x, P, status, nis)``."""
    return pose_correct(x, P, z, H3, R, idx, wrap_theta=wrap_theta, block_only=True)


def ci_fusion(x, P, z, H3, R, idx=POSE, wrap_theta=True):
    """Relative-stage fusion kernel ``"ci"``: covariance intersection of the pose block
    (:func:`ci_correct`).  Returns ``(x, P, status, w)``."""
    return ci_correct(x, P, z, H3, R, idx, wrap_theta=wrap_theta)


#: the fusion kernels of the cooperative (relative) correction, by the name a config gives
#: (``fusion: kf | ci``).  A kernel is ``f(x, P, z, H3, R, idx=POSE, wrap_theta=True) -> (x, P, status,
#: info)`` with ``z = H3 x_pose + noise(R)``; it must return the state unchanged with a status other
#: than :data:`OK` when it refuses.  A new fusion (e.g. split CI) is one function and one entry here.
FUSION_KERNELS = {"kf": kalman_fusion, "ci": ci_fusion}


def fusion_kernel(fusion):
    """The kernel named ``fusion`` (a key of :data:`FUSION_KERNELS`), or ``fusion`` itself if callable."""
    if callable(fusion):
        return fusion
    try:
        return FUSION_KERNELS[fusion]
    except KeyError:
        raise ValueError(f"unknown fusion {fusion!r}; known: {', '.join(FUSION_KERNELS)}") from None


# ---------------------------------------------------------------------------------------------------
# TCLA (Alg. 13)
# ---------------------------------------------------------------------------------------------------

def tcla_rows(pose1, infos: Sequence[NeighbourInfo], detections: dict, var_rho, var_phi,
              var_rho_nb=None, var_phi_nb=None):
    """Stacked range/bearing measurement of Alg. 13 (spec §2.6.1, reconstructed h and H).

    For each neighbour j: the own rows (rho_ij, phi_ij) if ``detections[j]`` exists, and the
    neighbour's rows (rho_ji, phi_ji) if it sees us.  R is block diagonal over neighbours, each block
    ``diag(sensor variances) + G_j P_j G_j^T`` with G_j the Jacobian w.r.t. the neighbour pose.
    Returns ``(z, h, H1, R, bearing_rows)`` (H1 is m x 3 over our pose) or None if no row.
    """
    var_rho_nb = var_rho if var_rho_nb is None else var_rho_nb
    var_phi_nb = var_phi if var_phi_nb is None else var_phi_nb
    zs, hs, H1s, blocks, brows = [], [], [], [], []
    m = 0
    for info in infos:
        p2 = np.asarray(info.pose, dtype=float)
        zj, hj, H1j, G, sv = [], [], [], [], []
        det = detections.get(info.sender)
        if det is not None:
            h, H1, H2 = rel.own_rb_model(pose1, p2)
            zj += [det.rho, det.phi]; hj += list(h); H1j.append(H1); G.append(H2)
            sv += [var_rho, var_phi]
        if info.sees_us:
            h, H1, H2 = rel.neighbour_rb_model(pose1, p2)
            zj += [info.rho_nb, info.phi_nb]; hj += list(h); H1j.append(H1); G.append(H2)
            sv += [var_rho_nb, var_phi_nb]
        if not zj:
            continue
        G = np.vstack(G)
        blocks.append(np.diag(sv) + G @ np.asarray(info.P, dtype=float) @ G.T)
        zs += zj; hs += hj; H1s += H1j
        brows += [m + 1 + 2 * q for q in range(len(zj) // 2)]
        m += len(zj)
    if m == 0:
        return None
    R = np.zeros((m, m))
    o = 0
    for B in blocks:
        n = B.shape[0]
        R[o:o + n, o:o + n] = B
        o += n
    return np.array(zs), np.array(hs), np.vstack(H1s), R, brows


def tcla_update(x, P, infos: Sequence[NeighbourInfo], detections: dict, var_rho, var_phi,
                idx=POSE, var_rho_nb=None, var_phi_nb=None, gate=math.inf, iterations=1):
    """Alg. 13 cooperative correction: one stacked EKF update of the whole state.

    The dimension of z, H, R follows N_D (here the number of rows available).  ``gate`` is a bound
    on nu^T S^-1 nu per row (the whole stacked update is refused above ``gate * m``).
    ``iterations`` > 1 (beyond the thesis): iterated EKF, h and H relinearised at the updated pose
    (Gauss-Newton, ``x_{i+1} = x_0 + K_i (z - h(x_i) - H_i (x_0 - x_i))``).  The single EKF step
    linearises (7.1) at the prior estimate; with a prior of 0.5 m std at a 1.4 m range its NEES after one
    update is ~190x too large (tests/test_cooperative.py), which is the regime of a G_RL robot meeting a
    neighbour after a long gap.  Returns ``(x, P, status, n_rows)``.
    """
    idx = list(idx)
    if not infos:
        return x, P, REFUSED_NONE, 0
    for info in infos:
        if not _finite(info.pose, info.P):
            return x, P, REFUSED_NAN, 0
    x0 = x
    xi = x
    for it in range(max(1, int(iterations))):
        rows = tcla_rows(xi[idx], infos, detections, var_rho, var_phi, var_rho_nb, var_phi_nb)
        if rows is None:
            return x0, P, REFUSED_NONE, 0
        z, h, H1, R, brows = rows
        if not _finite(z, R, h, H1):
            return x0, P, REFUSED_NAN, 0
        H = np.zeros((len(z), x.shape[0]))
        H[:, idx] = H1
        dx = x0 - xi
        dx[idx[2]] = float(rel.wrap(dx[idx[2]]))
        nu = z - h - H @ dx
        nu[brows] = rel.wrap(nu[brows])
        HP = H @ P
        S = HP @ H.T + R
        S = 0.5 * (S + S.T)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            return x0, P, REFUSED_SINGULAR, 0
        if it == 0:
            wv = np.linalg.solve(L, nu)
            if float(wv @ wv) > gate * len(z):
                return x0, P, REFUSED_GATE, 0
        Kt = np.linalg.solve(S, HP)
        xi = x0 + Kt.T @ nu
        xi[idx[2]] = float(rel.wrap(xi[idx[2]]))
    P = P - Kt.T @ HP
    return xi, 0.5 * (P + P.T), OK, len(z)


# ---------------------------------------------------------------------------------------------------
# ECLA (Alg. 14)
# ---------------------------------------------------------------------------------------------------

def relative_measurements(pose1, infos: Sequence[NeighbourInfo], detections: dict, var_rho, var_phi,
                          var_rho_nb=None, var_phi_nb=None, covariance="consistent",
                          full_neighbour_cov=False, thesis_bearing_convention=False,
                          own_var_theta=None, case2_heading_coupled=False):
    """z_r and R_r for every neighbour, with the detection case of §7.1.3 (own and/or its measurement).

    ``own_var_theta``: variance of our heading, added to the Case-2 R_r (see
    :func:`evloc_drake.models.relative.relative_pose_measurement`); None = thesis (theta1 exact).
    ``case2_heading_coupled``: Case-2 fixes with the heading column in H (same reference).

    Neighbours with no measurement either way, or with non-finite data, are skipped.
    """
    var_rho_nb = var_rho if var_rho_nb is None else var_rho_nb
    var_phi_nb = var_phi if var_phi_nb is None else var_phi_nb
    out = []
    for info in infos:
        det = detections.get(info.sender)
        own = det is not None and math.isfinite(det.rho) and math.isfinite(det.phi)
        nb = info.sees_us
        if own and nb:
            case = rel.CASE_MUTUAL
        elif own:
            case = rel.CASE_OWN_ONLY
        elif nb:
            case = rel.CASE_NEIGHBOUR_ONLY
        else:
            continue
        if not _finite(info.pose, info.P):
            continue
        m = rel.relative_pose_measurement(
            case, info.pose, info.P,
            rho12=det.rho if own else math.nan, phi12=det.phi if own else math.nan,
            rho21=info.rho_nb, phi21=info.phi_nb, theta1_hat=float(pose1[2]),
            var_rho12=var_rho, var_phi12=var_phi, var_rho21=var_rho_nb, var_phi21=var_phi_nb,
            covariance=covariance, full_neighbour_cov=full_neighbour_cov,
            thesis_bearing_convention=thesis_bearing_convention, neighbour=info.sender,
            var_theta1=float(own_var_theta) if own_var_theta is not None else 0.0,
            case2_heading_coupled=case2_heading_coupled)
        if _finite(m.z, m.R):
            out.append(m)
    return out


def select_measurements(meas, best_only=True, max_range=math.inf, max_score=math.inf):
    """§2.6.3: discard far (rho > max_range) and imprecise (trace R_r[xy] > max_score) neighbours; sort
    by score (lowest R_r first; ties: Case 1 first, then nearer).  Returns ``(kept, n_discarded)``."""
    keep = [m for m in meas if m.rho <= max_range and m.score <= max_score]
    keep.sort(key=lambda m: (m.score, m.case != rel.CASE_MUTUAL, m.rho))
    n_disc = len(meas) - len(keep)
    if best_only and keep:
        keep = keep[:1]
    return keep, n_disc


def ecla_update(x, P, meas: Iterable[rel.RelativeMeasurement], idx=POSE, fusion="kf", gate=math.inf):
    """Alg. 14 relative stage: for each retained neighbour, a sequential pose-block correction with
    ``H_r`` = I3 (Case 1) or [I2 0] (Cases 2/3) and R_r of (7.7)-(7.9) (cascade-reduced: x_v, P_v
    and cross terms unchanged, L12338-12341).  ``fusion="ci"``: covariance intersection instead.
    ``gate``: per-row bound on the normalised innovation (Kalman S, for both fusions); refused above it.
    Returns ``(x, P, n_fused, n_refused)``."""
    fuse = fusion_kernel(fusion)
    n_ok = n_bad = 0
    for m in meas:
        if math.isfinite(gate) and not _innovation_ok(x, P, m.z, m.H, m.R, idx, gate * len(m.z)):
            n_bad += 1
            continue
        x, P, st, _ = fuse(x, P, m.z, m.H, m.R, idx)
        if st == OK:
            n_ok += 1
        else:
            n_bad += 1
    return x, P, n_ok, n_bad


def _innovation_ok(x, P, z, H3, R, idx, gate, wrap_theta=True):
    idx = list(idx)
    nu = _innovation(np.asarray(z, dtype=float), H3, x[idx], wrap_theta)
    S = H3 @ P[np.ix_(idx, idx)] @ H3.T + R
    try:
        return float(nu @ np.linalg.solve(S, nu)) <= gate
    except np.linalg.LinAlgError:
        return False


def ecla_rb_update(x, P, infos, detections, var_rho, var_phi, idx=POSE, fusion="kf", gate=math.inf):
    """Variant of the ECLA relative stage with the (7.1) rows instead of z_r: one neighbour at a time
    (sequential, N_D corrections of 2-4 rows), pose block only.  ``fusion="ci"`` uses CI per neighbour
    (CI on the range/bearing rows, linearised at the current estimate)."""
    fuse = fusion_kernel(fusion)
    n_ok = n_bad = 0
    idx = list(idx)
    for info in infos:
        rows = tcla_rows(x[idx], [info], detections, var_rho, var_phi)
        if rows is None:
            continue
        z, h, H1, R, brows = rows
        nu = z - h
        nu[brows] = rel.wrap(nu[brows])
        # linearised pseudo-measurement of the pose: z_lin = H1 x_p + nu
        zl = H1 @ x[idx] + nu
        if math.isfinite(gate) and not _innovation_ok(x, P, zl, H1, R, idx, gate * len(zl), False):
            n_bad += 1
            continue
        x, P, st, _ = fuse(x, P, zl, H1, R, idx, wrap_theta=False)
        if st == OK:
            n_ok += 1
        else:
            n_bad += 1
    return x, P, n_ok, n_bad


# ---------------------------------------------------------------------------------------------------
# Events (§6.2.2.4 and §1.3.5)
# ---------------------------------------------------------------------------------------------------

EV_AREA = 1           # E2: R_A > R_A,lim (6.7)
EV_NEW_NEIGHBOUR = 2  # E4
EV_ND_MIN = 4         # E5: N_D >= N_D,min
EV_DISTANCE = 8       # E7: travelled distance since last cooperative correction


@dataclass
class TriggerConfig:
    ra_lim: float = 3.73
    robot_area: float = 0.9136            # A_Ri of Fig. 11.2 (thesis units)
    new_neighbour: bool = False           # E4
    nd_min: int = 0                       # E5 (0 = off); the thesis example is 3
    travel_distance: float = 0.0          # E7 (0 = off), metres


class CooperativeTrigger:
    """Decides when robot i initiates an exchange (principle 7, §1.3.5).  A request needs at least
    one neighbour in D_r (N_D >= 1); with N_D = 0 the event stays armed (L15267-15279)."""

    def __init__(self, cfg: TriggerConfig):
        self.cfg = cfg
        self._contacted: set = set()
        self._odometer = 0.0
        self._last_xy = None
        self.fired = {EV_AREA: 0, EV_NEW_NEIGHBOUR: 0, EV_ND_MIN: 0, EV_DISTANCE: 0}

    def ra(self, P_p) -> float:
        return events.area_ratio(np.asarray(P_p)[:2, :2], self.cfg.robot_area)

    def check(self, P_p, neighbours_in_range: Iterable[int], pose=None):
        """Return ``(reasons, R_A)``; ``reasons`` is a bit mask of EV_* (0 = no request)."""
        nbrs = set(neighbours_in_range)
        if pose is not None:
            xy = (float(pose[0]), float(pose[1]))
            if self._last_xy is not None:
                self._odometer += math.hypot(xy[0] - self._last_xy[0], xy[1] - self._last_xy[1])
            self._last_xy = xy
        self._contacted &= nbrs  # neighbours that left D_r may be contacted again (E4)
        ra = self.ra(P_p)
        if not nbrs:
            return 0, ra
        reasons = 0
        if ra > self.cfg.ra_lim:
            reasons |= EV_AREA
        if self.cfg.new_neighbour and (nbrs - self._contacted):
            reasons |= EV_NEW_NEIGHBOUR
        if self.cfg.nd_min > 0 and len(nbrs) >= self.cfg.nd_min:
            reasons |= EV_ND_MIN
        if self.cfg.travel_distance > 0 and self._odometer >= self.cfg.travel_distance:
            reasons |= EV_DISTANCE
        for ev in self.fired:
            if reasons & ev:
                self.fired[ev] += 1
        return reasons, ra

    def contacted(self, ids: Iterable[int]):
        """Record a completed cooperative correction with ``ids`` (resets E4 for them and E7)."""
        self._contacted |= set(ids)
        self._odometer = 0.0

    def copy(self) -> "CooperativeTrigger":
        """An independent copy (the mutable sets and counters copied, the config shared)."""
        c = CooperativeTrigger.__new__(CooperativeTrigger)
        c.cfg, c._odometer, c._last_xy = self.cfg, self._odometer, self._last_xy
        c._contacted, c.fired = set(self._contacted), dict(self.fired)
        return c


# ---------------------------------------------------------------------------------------------------
# NEES
# ---------------------------------------------------------------------------------------------------

def nees(err, P) -> float:
    """Normalised estimation error squared ``e^T P^-1 e`` (nan if P is singular or e non-finite).
    Mean NEES of a consistent filter is dim(e); averaged over M runs it is chi-square(M dim)/M."""
    err = np.asarray(err, dtype=float)
    P = np.asarray(P, dtype=float)
    if not (np.isfinite(err).all() and np.isfinite(P).all()):
        return math.nan
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return math.nan
    w = np.linalg.solve(L, err)
    return float(w @ w)


def pose_error(est, truth) -> np.ndarray:
    """est - truth with the angle wrapped."""
    e = np.asarray(est, dtype=float) - np.asarray(truth, dtype=float)
    e[..., 2] = rel.wrap(e[..., 2])
    return e


# ---------------------------------------------------------------------------------------------------
# A pose-only local filter for odometry-only robots
# ---------------------------------------------------------------------------------------------------

@dataclass
class OdometryEKF:
    """Pose filter driven by measured body velocities (v, w): mean by (3.11) (``pose_step``), covariance
    by (5.42) ``P = A_p P A_p^T + A_pv Sigma_v A_pv^T + Q_p``, with the velocity noise
    ``Sigma_v = diag((a_v |v| + b_v)^2, (a_w |w| + b_w)^2)`` per second (scaled by 1/dt to a
    per-sample variance of the step-averaged velocity) and ``Q_p = q_p dt``.  n = 3, pose_index = (0,1,2).
    """

    a_v: float = 0.1
    b_v: float = 0.01
    a_w: float = 0.1
    b_w: float = 0.02
    q_p: tuple = (1e-5, 1e-5, 1e-5)
    n: int = 3
    pose_index: tuple = POSE

    def predict(self, x, P, v, w, dt):
        if not (math.isfinite(v) and math.isfinite(w) and dt > 0):
            return x, P
        vel = (v, w)
        xn = differential.pose_step(x, vel, dt)
        xn[2] = float(rel.wrap(xn[2]))
        Ap, Apv = differential.pose_jacobians(x, vel, dt)
        sv = self.a_v * abs(v) + self.b_v
        sw = self.a_w * abs(w) + self.b_w
        Sv = np.diag([sv * sv / dt, sw * sw / dt])
        Pn = Ap @ P @ Ap.T + Apv @ Sv @ Apv.T + np.diag(self.q_p) * dt
        return xn, 0.5 * (Pn + Pn.T)

    def pose_covariance(self, P):
        return P[:3, :3]
