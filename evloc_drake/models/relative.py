"""Relative range/bearing sensing between two robots and the relative pose "sensor" of thesis ch. 7.

numpy only.  Poses are ``[x, y, theta]`` in the world frame; bearings are measured counter-clockwise
from the observer's heading, in (-pi, pi], and ``phi = 0`` means the neighbour is straight ahead
(thesis L11972-11976).

Notation (thesis Fig. 7.1): robot 1 (``i``, the one that estimates its own pose) and robot 2 (``j``,
the neighbour whose pose ``L2`` and covariance ``P2`` arrive by message).  ``rho12, phi12`` are
measured by robot 1 looking at robot 2; ``rho21, phi21`` by robot 2 looking at robot 1.

Equations:
- (7.1) range and bearing, ``psi = phi12 + theta1 = atan2(dy, dx)``.
- (7.2) Case 1 (mutual detection) -> full pose; (7.3) Case 2 (only robot 1 detects) -> (x1, y1);
  (7.4) Case 3 (only robot 2 detects) -> (x1, y1).
- (7.6) ``R_r = J R_u J^T`` with the closed forms (7.7), (7.8), (7.9).

Bearing sign.  The printed (7.2)/(7.4) use ``psi = pi - phi21 + theta2``, which is inconsistent with
``psi = phi12 + theta1`` when both bearings are CCW-positive (spec ch6_7_events.md §2.4, erratum 8;
counter-example in the tests).  The geometrically consistent form ``psi = wrap(theta2 + phi21 + pi)`` is
the default; ``thesis_bearing_convention=True`` reproduces the printed one.

Covariance.  Two propagations are offered:
- ``"thesis"``: the printed (7.7)-(7.9).  Cases 1/2 treat theta1 as exact in the (x, y) rows, and Case 1
  uses sigma_phi12 in the (x, y) rows although (7.2) computes (x1, y1) from (theta2, phi21).
- ``"consistent"`` (default): the Jacobian of the equations actually used to compute ``z_r``.  For
  Case 1 that is (7.2) fully substituted (the review note of spec §2.6.2); Cases 2/3 coincide with the
  thesis forms (Case 2 still takes theta1 as the own estimate, as (7.3) does).  A Monte-Carlo test
  checks this one against the sample covariance.
The neighbour covariance enters either as its diagonal (the thesis: R_{Mr,iR} diagonal, L12375) or in
full (``full_neighbour_cov=True``, keeps the x2/y2/theta2 cross terms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * np.pi

#: detection cases
NO_DETECTION = 0
CASE_MUTUAL = 1        # (7.2)
CASE_OWN_ONLY = 2      # (7.3)
CASE_NEIGHBOUR_ONLY = 3  # (7.4)

H_POSE = np.eye(3)
H_XY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def wrap(a):
    """Wrap angle(s) to (-pi, pi]."""
    return a - TWO_PI * np.ceil((np.asarray(a, dtype=float) - np.pi) / TWO_PI)


def range_bearing(pose_obs, pose_tgt):
    """(7.1): range and bearing of ``pose_tgt`` as seen from ``pose_obs``.

    Works on single poses ``(3,)`` or stacks ``(..., 3)``.  Returns ``(rho, phi)`` with phi in (-pi, pi].
    """
    pose_obs = np.asarray(pose_obs, dtype=float)
    pose_tgt = np.asarray(pose_tgt, dtype=float)
    dx = pose_tgt[..., 0] - pose_obs[..., 0]
    dy = pose_tgt[..., 1] - pose_obs[..., 1]
    rho = np.hypot(dx, dy)
    phi = wrap(np.arctan2(dy, dx) - pose_obs[..., 2])
    return rho, phi


def detection_case(rho, D_own, D_nb):
    """The three detection cases of §7.1.3 for one pair at distance ``rho``.

    Robot 1 (own) has detection radius ``D_own``, robot 2 ``D_nb``.  Returns 1 (mutual), 2 (only own
    detects), 3 (only the neighbour detects) or 0 (neither).  Inclusive at the radius (rho <= D).
    """
    own = rho <= D_own
    nb = rho <= D_nb
    if own and nb:
        return CASE_MUTUAL
    if own:
        return CASE_OWN_ONLY
    if nb:
        return CASE_NEIGHBOUR_ONLY
    return NO_DETECTION


def psi_from_neighbour(theta2, phi21, thesis_bearing_convention=False):
    """Global bearing from robot 1 to robot 2 built from the neighbour's measurement (7.2)/(7.4).

    Consistent: ``psi = wrap(theta2 + phi21 + pi)``; printed thesis form: ``psi = wrap(pi - phi21 + theta2)``.
    """
    if thesis_bearing_convention:
        return wrap(np.pi - phi21 + theta2)
    return wrap(theta2 + phi21 + np.pi)


def case1_pose(pose2, rho12, phi12, phi21, thesis_bearing_convention=False):
    """(7.2) mutual detection: ``psi`` from the neighbour, ``theta1 = psi - phi12``, position along -psi."""
    x2, y2, th2 = pose2
    psi = psi_from_neighbour(th2, phi21, thesis_bearing_convention)
    return np.array([x2 - rho12 * np.cos(psi), y2 - rho12 * np.sin(psi), wrap(psi - phi12)])


def case2_position(pose2, rho12, phi12, theta1):
    """(7.3) only robot 1 detects: ``psi = phi12 + theta1`` with theta1 = own estimate; returns (x1, y1)."""
    psi = phi12 + theta1
    return np.array([pose2[0] - rho12 * np.cos(psi), pose2[1] - rho12 * np.sin(psi)])


def case3_position(pose2, rho21, phi21, thesis_bearing_convention=False):
    """(7.4) only robot 2 detects (altruistic): ``psi`` from the neighbour; returns (x1, y1)."""
    psi = psi_from_neighbour(pose2[2], phi21, thesis_bearing_convention)
    return np.array([pose2[0] - rho21 * np.cos(psi), pose2[1] - rho21 * np.sin(psi)])


# ---------------------------------------------------------------------------------------------------
# Covariance propagation (7.6)-(7.9)
# ---------------------------------------------------------------------------------------------------

def case1_jacobian(psi, rho12, covariance="consistent"):
    """Gradient of the Case-1 relative model w.r.t. u* = [x2 y2 theta2 rho12 phi12 phi21] (3x6).

    ``"thesis"`` is the printed matrix of (7.7) (rows for x1, y1 treat theta1 as exact, so they
    depend on phi12); ``"consistent"`` is the Jacobian of (7.2) as computed (x1, y1 from psi(theta2, phi21)).
    Both written in terms of psi; they do not depend on the sign convention used to obtain psi except
    through the sign of d/dphi21, which does not change J R J^T for a diagonal R.
    """
    c, s = np.cos(psi), np.sin(psi)
    if covariance == "thesis":
        return np.array([[1.0, 0.0, 0.0, -c, rho12 * s, 0.0],
                         [0.0, 1.0, 0.0, -s, -rho12 * c, 0.0],
                         [0.0, 0.0, 1.0, 0.0, -1.0, -1.0]])
    if covariance == "consistent":
        # x1 = x2 - rho cos(psi), y1 = y2 - rho sin(psi), theta1 = psi - phi12, psi = theta2 + phi21 + pi
        return np.array([[1.0, 0.0, rho12 * s, -c, 0.0, rho12 * s],
                         [0.0, 1.0, -rho12 * c, -s, 0.0, -rho12 * c],
                         [0.0, 0.0, 1.0, 0.0, -1.0, 1.0]])
    raise ValueError(f"unknown covariance model {covariance!r}")


def case2_jacobian(psi, rho12):
    """(7.8) gradient w.r.t. u* = [x2 y2 rho12 phi12] (2x4)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[1.0, 0.0, -c, rho12 * s],
                     [0.0, 1.0, -s, -rho12 * c]])


def case3_jacobian(psi, rho21):
    """(7.9) gradient w.r.t. u* = [x2 y2 theta2 rho21 phi21] (2x5), for psi = theta2 + phi21 + pi.

    (With the printed psi = pi - phi21 + theta2 the phi21 column flips sign; J R J^T is the same.)
    """
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[1.0, 0.0, rho21 * s, -c, rho21 * s],
                     [0.0, 1.0, -rho21 * c, -s, -rho21 * c]])


def case1_cov_thesis(psi, rho12, r):
    """Closed form (7.7): r = (r11..r66) = variances of (x2, y2, theta2, rho12, phi12, phi21)."""
    r11, r22, r33, r44, r55, r66 = r
    c, s = np.cos(psi), np.sin(psi)
    r1a = r55 * rho12**2 * s**2 + r44 * c**2 + r11
    r1b = -r55 * rho12**2 * c * s + r44 * c * s
    r1c = -r55 * rho12 * s
    r1e = r55 * rho12**2 * c**2 + r44 * s**2 + r22
    r1f = r55 * rho12 * c
    r1i = r33 + r55 + r66
    return np.array([[r1a, r1b, r1c], [r1b, r1e, r1f], [r1c, r1f, r1i]])


def case2_cov_thesis(psi, rho12, r):
    """Closed form (7.8): r = variances of (x2, y2, rho12, phi12)."""
    r11, r22, r33, r44 = r
    c, s = np.cos(psi), np.sin(psi)
    r1a = r44 * rho12**2 * s**2 + r33 * c**2 + r11
    r1b = -r44 * rho12**2 * c * s + r33 * c * s
    r1d = r44 * rho12**2 * c**2 + r33 * s**2 + r22
    return np.array([[r1a, r1b], [r1b, r1d]])


def case3_cov_thesis(psi, rho21, r):
    """Closed form (7.9) in the convention-free psi-form: r = variances of (x2, y2, theta2, rho21, phi21)."""
    r11, r22, r33, r44, r55 = r
    c, s = np.cos(psi), np.sin(psi)
    a = (r33 + r55) * rho21**2
    return np.array([[r11 + r44 * c**2 + a * s**2, (r44 - a) * c * s],
                     [(r44 - a) * c * s, r22 + r44 * s**2 + a * c**2]])


@dataclass(frozen=True)
class RelativeMeasurement:
    """A pose "measurement" z_r of robot 1 built from a neighbour (thesis (7.5): z_r = H_r x_p)."""

    case: int
    z: np.ndarray       # (3,) for Case 1, (2,) otherwise
    R: np.ndarray       # matching covariance
    H: np.ndarray       # 3x3 identity (Case 1) or [I2 0] (Cases 2/3)
    neighbour: int = -1
    rho: float = np.nan

    @property
    def score(self) -> float:
        """Selection score (spec §2.6.3): trace of the position block of R_r (lower is better)."""
        return float(self.R[0, 0] + self.R[1, 1])


def _input_cov(P2, idx, sensor_var, full):
    """Covariance of the relative-model inputs: neighbour pose entries ``idx`` then sensor variances."""
    P2 = np.asarray(P2, dtype=float)
    m = len(idx)
    Ru = np.zeros((m + len(sensor_var), m + len(sensor_var)))
    blk = P2[np.ix_(idx, idx)]
    Ru[:m, :m] = blk if full else np.diag(np.diag(blk))
    Ru[m:, m:] = np.diag(sensor_var)
    return Ru


def relative_pose_measurement(case, pose2, P2, *, rho12=np.nan, phi12=np.nan, rho21=np.nan,
                              phi21=np.nan, theta1_hat=np.nan, var_rho12=0.0, var_phi12=0.0,
                              var_rho21=0.0, var_phi21=0.0, covariance="consistent",
                              full_neighbour_cov=False, thesis_bearing_convention=False,
                              neighbour=-1, var_theta1=0.0, case2_heading_coupled=False):
    """Build z_r and R_r (7.2)-(7.9) for one neighbour.

    ``pose2, P2``: the neighbour's pose and 3x3 covariance from its message (i_R).
    ``var_rho12, var_phi12``: own sensor noise variances; ``var_rho21, var_phi21``: the neighbour's.
    ``var_theta1``: variance of the own heading estimate used by Case 2 (7.3).  The thesis takes theta1
    as exact (0, the default); with ``covariance="consistent"`` a positive value adds the term
    ``var_theta1 * rho12^2 * U_phi`` (theta1 enters (7.3) exactly like phi12).
    ``case2_heading_coupled``: beyond the thesis.  (7.3) computes z_r from the own heading estimate, so
    z_r is correlated with the state and a heading error is copied into the position fix (on MRCLAM
    this makes the thesis form diverge).  Coupled form: linearise (7.3) in the true theta1,
    ``z_r = x1 + rho12 [-sin psi, cos psi] (theta1 - theta1_hat)``, i.e. ``H = [[1,0,-rho s],[0,1,rho c]]``
    and the stored z is ``z_r + H[:, 2] theta1_hat`` so that ``z - H x_hat = z_r - (x1_hat, y1_hat)``.
    The heading is then corrected by Case-2 fixes, and var_theta1 must not be added.
    Returns a :class:`RelativeMeasurement` or raises ``ValueError`` for an impossible case.
    """
    pose2 = np.asarray(pose2, dtype=float)
    if case == CASE_MUTUAL:
        z = case1_pose(pose2, rho12, phi12, phi21, thesis_bearing_convention)
        psi = z[2] + phi12
        J = case1_jacobian(psi, rho12, covariance)
        Ru = _input_cov(P2, [0, 1, 2], [var_rho12, var_phi12, var_phi21], full_neighbour_cov)
        return RelativeMeasurement(case, z, _sym(J @ Ru @ J.T), H_POSE, neighbour, float(rho12))
    if case == CASE_OWN_ONLY:
        z = case2_position(pose2, rho12, phi12, theta1_hat)
        psi = phi12 + theta1_hat
        J = case2_jacobian(psi, rho12)
        coupled = bool(case2_heading_coupled)
        vphi = var_phi12 + (var_theta1 if (covariance == "consistent" and not coupled) else 0.0)
        Ru = _input_cov(P2, [0, 1], [var_rho12, vphi], full_neighbour_cov)
        H = H_XY
        if coupled:
            H = np.array([[1.0, 0.0, -rho12 * np.sin(psi)], [0.0, 1.0, rho12 * np.cos(psi)]])
            z = z + H[:, 2] * theta1_hat
        return RelativeMeasurement(case, z, _sym(J @ Ru @ J.T), H, neighbour, float(rho12))
    if case == CASE_NEIGHBOUR_ONLY:
        z = case3_position(pose2, rho21, phi21, thesis_bearing_convention)
        psi = psi_from_neighbour(pose2[2], phi21, thesis_bearing_convention)
        J = case3_jacobian(psi, rho21)
        Ru = _input_cov(P2, [0, 1, 2], [var_rho21, var_phi21], full_neighbour_cov)
        return RelativeMeasurement(case, z, _sym(J @ Ru @ J.T), H_XY, neighbour, float(rho21))
    raise ValueError(f"no relative measurement for detection case {case!r}")


# ---------------------------------------------------------------------------------------------------
# Range/bearing rows for the stacked TCLA update (Alg. 13, reconstructed h/H of spec §2.6.1)
# ---------------------------------------------------------------------------------------------------

def own_rb_model(pose1, pose2):
    """h and Jacobians of (7.1) seen from robot 1: returns (h (2,), H1 (2x3) w.r.t. pose1, H2 (2x3) w.r.t. pose2)."""
    dx = pose2[0] - pose1[0]
    dy = pose2[1] - pose1[1]
    q = dx * dx + dy * dy
    rho = np.sqrt(q)
    h = np.array([rho, wrap(np.arctan2(dy, dx) - pose1[2])])
    H1 = np.array([[-dx / rho, -dy / rho, 0.0], [dy / q, -dx / q, -1.0]])
    H2 = np.array([[dx / rho, dy / rho, 0.0], [-dy / q, dx / q, 0.0]])
    return h, H1, H2


def neighbour_rb_model(pose1, pose2):
    """h and Jacobians of (7.1) seen from robot 2 (rho21, phi21): (h, H1 w.r.t. pose1, H2 w.r.t. pose2)."""
    h, H2, H1 = own_rb_model(pose2, pose1)
    return h, H1, H2


def _sym(M):
    return 0.5 * (M + M.T)


def compose(x, d) -> np.ndarray:
    """Pose composition x (+) d with d in the frame of x; heading wrapped."""
    c, s = math.cos(x[2]), math.sin(x[2])
    return np.array([x[0] + c * d[0] - s * d[1], x[1] + s * d[0] + c * d[1], float(wrap(x[2] + d[2]))])


def relative_motion(a, b) -> np.ndarray:
    """d with compose(a, d) = b (heading difference unwrapped to (-pi, pi])."""
    c, s = math.cos(a[2]), math.sin(a[2])
    ex, ey = b[0] - a[0], b[1] - a[1]
    return np.array([c * ex + s * ey, -s * ex + c * ey, float(wrap(b[2] - a[2]))])
