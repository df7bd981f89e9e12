"""Decentralized cooperative localization with factored cross-covariances (beyond the thesis).

Method: Luft, Schubert, Roumeliotis and Burgard, "Recursive decentralized localization for multi-robot
systems with asynchronous pairwise communication", IJRR 37(10), 2018.  Every robot i keeps its state
x_i, its covariance P_ii and, for every robot j it has exchanged with, a factor sigma_ij of their
cross-covariance, ``P_ij = sigma_ij sigma_ji^T`` (sigma_ji is held by j).  numpy only.

- Propagation ``x_i = f(x_i, u)``, ``P_ii = F P_ii F^T + Q``, ``sigma_ij = F sigma_ij`` for every j:
  exact, as process noise is independent between robots (:meth:`LuftRobot.predict`).
- Private update (landmark, global pose of an advanced robot): Kalman update of (x_i, P_ii) and
  ``sigma_ij = (I - K H) sigma_ij``: exact (:meth:`LuftRobot.absolute_update`).
- Relative update with robot j's message (its pose, P_jj and sigma_ji): the cross-covariance is formed
  exactly, ``P_ij = sigma_ij sigma_ji^T``, and the measurement ``z = h(x_i, x_j) + v`` is fused with the
  joint prior [[P_ii, P_ij], [P_ji, P_jj]] (:func:`joint_update`).  The robot that fuses updates its own
  state (one-sided: x_j is not changed, so no third message is needed); the pair's cross term becomes
  ``P_ij+ = P_ij - K_i (H_i P_ij + H_j P_jj)``, which i keeps as sigma_ij while j, having sent its
  factor, set sigma_ji = I (:meth:`LuftRobot.outgoing`).  For 2 robots this is exactly the centralized
  filter with the same gains (tests).  The cross terms with the robots l outside the pair are not
  observable without communication; Luft et al.'s approximation ``sigma_il = P_ii+ P_ii^-1 sigma_il``
  is used (exact when l is uncorrelated with the pair, e.g. before their first exchange).
- Third-party bound (``bound_third_party=True``).  The approximation treats the part of the peer's error
  that our prior does not explain, ``r_j = e_j - P_ji P_ii^-1 e_i``, as independent of every other robot;
  its exact cross term ``-K_i H_j Cov(r_j, e_l)`` is dropped.  In chains (j met l, then i fuses j) that is
  the same information counted twice when i meets l, and it compounds with the team: the expected NEES of
  the estimator (its exact error covariance, linear tests) is 2.5 for 3 robots, 4.2-6 for 4, 10-14 for 6
  exchanging at random (the README gives the coop10 figures).  The bound keeps, per robot and per source, the covariance of that dropped part (:attr:`LuftRobot.dependent`,
  propagated like the error) and fuses with pair priors inflated to cover the unknown cross terms
  (:meth:`LuftRobot.bounded_prior`, a split-covariance-intersection bound); a message carries the sender's
  dependent pose covariance (+24 bytes, :data:`BOUND_EXTRA_BYTES`).  Not a proof: the dependent parts are
  added, not bounded, when they combine, and taken as uncorrelated with the rest of the own error; in the
  tests' linear teams every robot's P_ii covers its actual error covariance at every step.  With few
  limited robots it is conservative, so the MRCLAM replay keeps Luft's form.
- Second-order noise (``receive(second_order=...)``, :func:`range_bearing_second_order`).  The range and
  bearing (7.1) are curved in the pair's relative position (level sets: circles and rays); when that
  position's uncertainty is comparable to the range, the linearised update takes the curvature's error as
  information (a robot that wandered alone, P_xy ~ 0.4 m^2, meeting a neighbour at 1 m).  The second-order
  EKF's term (Bar-Shalom, Li and Kirubarajan 2001, §10.3.3), ``R_kl += tr(Hs_k P_rel Hs_l P_rel) / 2``
  with the Hessians Hs of h and the relative position's prior covariance P_rel, covers it.
- Each measurement must be fused by one robot only (its observer): fusing the same range/bearing at
  both ends would count its noise twice, which the factors do not represent.

Bookkeeping of the factors (restart, loss).  Every factor has a version, bumped when its owner sends
it (and replaces it by I); a message carries the factor, its version, the version of the receiver's
factor it pairs with, the sender's restart epoch and the receiver epoch the factor refers to.  The
receiver (:meth:`LuftRobot.receive`) checks them:

- the sender restarted (new epoch): our factor refers to its previous life; its new prior is
  independent of everything, so the cross term is exactly zero: the factor is dropped
  (``peer_restarted``) and the update goes on;
- the sender's factor refers to a previous epoch of ours: zero as well (``stale_factor``);
- versions that do not pair (a lost message, a factor missing at one end): the cross-covariance is
  unknown.  The update is refused (``factor_mismatch`` / ``factor_missing``), the receiver doubles its
  covariance and drops the factor; the sender does the same on our next message (it then sees our
  factor missing).  With both covariances doubled and no cross term the pair's joint covariance is an
  upper bound of the true one (covariance intersection with w = 1/2), so the pair resumes from zero.

Wire cost (:data:`EXTRA_FIELDS`, :data:`EXTRA_BYTES`): the 3x3 factor as 9 float32 and four uint16
(factor version, paired version, sender epoch, receiver epoch; version 0xFFFF = no factor):
44 bytes more than the 79-byte format of :mod:`evloc_drake.estimation.messages`, 123 bytes in all.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Dict, Optional, Sequence

import numpy as np

from evloc_drake.models import relative as rel

OK = "ok"
REFUSED_NAN = "nan"
REFUSED_SINGULAR = "singular"
REFUSED_GATE = "gated"
REFUSED_MISMATCH = "factor_mismatch"
REFUSED_MISSING = "factor_missing"
PEER_RESTARTED = "peer_restarted"
BOUND_NO_GAIN = "bound_no_gain"
#: scale pairs (c1, c2) tried by the third-party bound (:meth:`LuftRobot.bounded_prior`)
BOUND_SCALES = ((1.0, 1.0), (0.3, 0.3), (3.0, 3.0), (0.3, 3.0), (3.0, 0.3))
STALE_FACTOR = "stale_factor"

#: counters kept by every robot
COUNTERS = ("fused", "absorbed", REFUSED_NAN, REFUSED_SINGULAR, REFUSED_GATE, REFUSED_MISMATCH,
            REFUSED_MISSING, PEER_RESTARTED, STALE_FACTOR, "restarts", "inflations", "cross_clipped",
            BOUND_NO_GAIN)

NO_FACTOR = 0xFFFF
#: fields a Luft message adds to the 79-byte format: (name, struct code)
EXTRA_FIELDS = (("sigma", "9f"), ("factor_version", "H"), ("paired_version", "H"), ("sender_epoch", "H"),
                ("receiver_epoch", "H"))
EXTRA_FORMAT = "<" + "".join(c for _, c in EXTRA_FIELDS)
EXTRA_BYTES = struct.calcsize(EXTRA_FORMAT)
#: what the third-party bound (``LuftRobot(bound_third_party=True)``) adds on top: the sender's dependent
#: pose covariance (symmetric 3x3, 6 float32)
_BOUND_FORMAT = "<6f"
BOUND_EXTRA_BYTES = struct.calcsize(_BOUND_FORMAT)


@dataclass
class FactorMessage:
    """What a Luft message adds to the pose message (see the module docstring).  ``sigma`` is None when
    the sender holds no factor for the receiver (never exchanged, or dropped)."""

    sender: int
    receiver: int
    sigma: Optional[np.ndarray]
    version: int               # version of ``sigma`` at the sender (-1 with no factor)
    paired_version: int        # version of the receiver's factor that ``sigma`` pairs with (-1: any)
    sender_epoch: int
    receiver_epoch: int        # epoch of the receiver that ``sigma`` refers to (-1 with no factor)
    #: third-party bound: the sender's dependent pose covariance, excluding the part it got from the
    #: receiver (None: none, or the bound is off)
    dependent: Optional[np.ndarray] = None

    def pack(self, bound: bool = False) -> bytes:
        """The :data:`EXTRA_BYTES` bytes appended to the pose message; ``bound``: then the dependent pose
        covariance (upper triangle, :data:`BOUND_EXTRA_BYTES`, zeros when there is none)."""
        s = np.zeros(9) if self.sigma is None else np.asarray(self.sigma, float).reshape(-1)
        enc = lambda v: NO_FACTOR if v < 0 else int(v) & 0xFFFF   # noqa: E731
        out = struct.pack(EXTRA_FORMAT, *(float(v) for v in s), enc(self.version if self.sigma is not None else -1),
                          enc(self.paired_version), enc(self.sender_epoch), enc(self.receiver_epoch))
        if bound:
            D = np.zeros((3, 3)) if self.dependent is None else np.asarray(self.dependent, float)
            out += struct.pack(_BOUND_FORMAT, *(float(D[a, b]) for a, b in zip(*np.triu_indices(3))))
        return out

    @staticmethod
    def unpack(b: bytes, sender: int, receiver: int) -> "FactorMessage":
        f = struct.unpack(EXTRA_FORMAT, b[:EXTRA_BYTES])
        dec = lambda v: -1 if v == NO_FACTOR else int(v)   # noqa: E731
        ver = dec(f[9])
        sigma = None if ver < 0 else np.array(f[:9]).reshape(3, 3)   # the wire format is for 3-D poses
        dep = None
        if len(b) == EXTRA_BYTES + BOUND_EXTRA_BYTES:
            D = np.zeros((3, 3))
            D[np.triu_indices(3)] = struct.unpack(_BOUND_FORMAT, b[EXTRA_BYTES:])
            D = D + np.triu(D, 1).T
            dep = D if np.any(D) else None
        return FactorMessage(sender, receiver, sigma, ver, dec(f[10]), dec(f[11]), dec(f[12]), dep)


@dataclass
class Factor:
    sigma: np.ndarray
    version: int = 0
    paired_version: int = -1     # -1: the peer's factor created from our last message (any version)
    peer_epoch: int = 0


def _finite(*arrays) -> bool:
    """No NaN/inf anywhere (a sum that overflows is refused too)."""
    return all(math.isfinite(float(np.sum(a))) for a in arrays)


def _stack_second_order(fns):
    """One second-order function for stacked groups: biases concatenated, extra noise block diagonal."""
    if not fns:
        return None

    def stacked(*args):
        parts = [f(*args) for f in fns]
        m = sum(len(b) for b, _ in parts)
        R = np.zeros((m, m))
        o = 0
        for b, Re in parts:
            R[o:o + len(b), o:o + len(b)] = Re
            o += len(b)
        return np.concatenate([np.atleast_1d(b) for b, _ in parts]), R
    return stacked


def _with_second_order(rows, relinearize, terms):
    """Rows (and their relinearisation) with the second-order terms ``(bias, R_extra)`` applied."""
    bias, R_extra = terms
    bias = np.atleast_1d(np.asarray(bias, float))
    R_extra = np.atleast_2d(np.asarray(R_extra, float))

    def apply(r):
        return np.atleast_1d(np.asarray(r[0], float)) - bias, r[1], r[2], np.atleast_2d(r[3]) + R_extra
    lin = None if relinearize is None else (lambda xi, xj: apply(relinearize(xi, xj)))
    return apply(rows), lin


def _stack(groups):
    """Stack row groups ``(nu, H_own, H_peer, R)`` (R block diagonal)."""
    m_rows = sum(len(g[0]) for g in groups)
    R = np.zeros((m_rows, m_rows))
    o = 0
    for g in groups:
        n = len(g[0])
        R[o:o + n, o:o + n] = g[3]
        o += n
    return (np.concatenate([np.atleast_1d(g[0]) for g in groups]), np.vstack([g[1] for g in groups]),
            np.vstack([g[2] for g in groups]), R)


def joint_update(Pii, Pjj, Pij, nu, Hi, Hj, R):
    """Kalman update of a pair with joint prior [[Pii, Pij], [Pij^T, Pjj]] and ``z = Hi x_i + Hj x_j + v``.

    Returns ``dict(Ki, Kj, S, Pii, Pjj, Pij)`` (posterior blocks) or raises ``np.linalg.LinAlgError``
    when S is not positive definite.  ``nu`` is only used for the NIS (``nis`` in the dict).
    """
    Hi = np.atleast_2d(Hi)
    Hj = np.atleast_2d(Hj)
    HPi = Hi @ Pii + Hj @ Pij.T          # (H P) columns of i
    HPj = Hi @ Pij + Hj @ Pjj            # (H P) columns of j
    S = HPi @ Hi.T + HPj @ Hj.T + R
    S = 0.5 * (S + S.T)
    L = np.linalg.cholesky(S)                # raises unless S is positive definite
    ni = HPi.shape[1]
    Y = np.linalg.solve(L, np.column_stack([HPi, HPj, nu]))
    w = Y[:, -1]
    KT = np.linalg.solve(L.T, Y[:, :-1])
    Ki, Kj = KT[:, :ni].T, KT[:, ni:].T
    Pii_n = Pii - Ki @ HPi
    Pjj_n = Pjj - Kj @ HPj
    return dict(Ki=Ki, Kj=Kj, S=S, nis=float(w @ w), Hi=Hi, Hj=Hj, R=R, Pii=0.5 * (Pii_n + Pii_n.T),
                Pjj=0.5 * (Pjj_n + Pjj_n.T), Pij=Pij - Ki @ HPj)


def admissible_cross(Pii, Pjj, C, margin=1e-3):
    """Guard against an indefinite pair prior.  Luft et al.'s third-party approximation does not keep
    the team's joint covariance positive semidefinite (tests: random linear sequences reach a negative
    eigenvalue), and an indefinite [[Pii, C], [C^T, Pjj]] can turn the posterior P_ii indefinite.  If the
    correlation ``||Lii^-1 C Ljj^-T||_2`` (L: Cholesky factors) is >= 1 - margin, C is scaled down to
    that bound.  Returns ``(C, clipped)``."""
    try:
        Li = np.linalg.cholesky(Pii)
        Lj = np.linalg.cholesky(Pjj)
    except np.linalg.LinAlgError:
        return C, False
    Cn = np.linalg.solve(Lj, np.linalg.solve(Li, C).T).T
    if float(np.sqrt(np.sum(Cn * Cn))) < (1.0 - margin) * (1.0 - 1e-9):
        return C, False                  # the Frobenius norm bounds the 2-norm: no SVD needed
    s = float(np.linalg.norm(Cn, 2))
    if s < 1.0 - margin:
        return C, False
    return C * ((1.0 - margin) / s), True


def third_party_gain(P_prior, P_post):
    """Luft et al.'s factor update for robots outside the pair: ``P_post P_prior^-1`` (pseudo-inverse for
    a singular prior, e.g. an exactly known advanced robot, whose cross terms are zero anyway)."""
    try:
        return np.linalg.solve(P_prior, P_post).T        # P symmetric: (P_prior^-1 P_post)^T
    except np.linalg.LinAlgError:
        return P_post @ np.linalg.pinv(P_prior, rcond=1e-12, hermitian=True)


@dataclass
class LuftRobot:
    """One robot's share of the decentralized filter: state, covariance, factors, counters.

    The state may be longer than the pose; messages carry the pose block ``pose_index`` (the factor is
    ``n x d``, d = len(pose_index): cross-covariance of the whole own state with the peer's pose).  Own state entries outside
    the pose are never sent.
    """

    id: int
    x: np.ndarray
    P: np.ndarray
    pose_index: tuple = (0, 1, 2)
    angle_index: Optional[int] = 2        # state entry wrapped to (-pi, pi] (None: no angle)
    epoch: int = 0
    factors: Dict[int, Factor] = field(default_factory=dict)
    counts: Dict[str, int] = field(default_factory=lambda: {c: 0 for c in COUNTERS})
    _dropped: set = field(default_factory=set)
    peer_result: Optional[tuple] = None   # (pose, P_pose) for the peer after a two-sided update
    #: bound the error of Luft et al.'s third-party approximation (see :meth:`bounded_prior`)
    bound_third_party: bool = False
    #: dependent covariance per source robot: the part of our error whose correlation with the robots other
    #: than the source is not in the factors (n x n each; only with ``bound_third_party``)
    dependent: Dict[int, np.ndarray] = field(default_factory=dict)
    #: the last pairwise update's ``(K_i, H_i, H_j, R)`` (None if the last message was not fused): what an
    #: audit of the estimator's actual error covariance needs (luft_group.run(audit=True))
    last_gain: Optional[tuple] = None

    def __post_init__(self):
        self.x = np.array(self.x, dtype=float)
        self.P = np.array(self.P, dtype=float)
        d = len(self.pose_index)
        # the pose block as a slice when it leads the state (the common case; plain views, no fancy index)
        self._pose_slice = slice(0, d) if tuple(self.pose_index) == tuple(range(d)) else None

    # -- local steps ---------------------------------------------------------------------------------

    def predict(self, F, Q, x_new=None):
        """``x = x_new`` (or F x), ``P = F P F^T + Q``, every factor ``sigma = F sigma``."""
        F = np.asarray(F, dtype=float)
        self.x = F @ self.x if x_new is None else np.array(x_new, dtype=float)
        P = F @ self.P @ F.T + np.asarray(Q, dtype=float)
        self.P = 0.5 * (P + P.T)
        for f in self.factors.values():
            f.sigma = F @ f.sigma
        self._transform_dependent(F)

    def predict_fast(self, F, Q, x_new):
        """:meth:`predict` for float arrays ``F``, ``Q`` and a fresh ``x_new`` (no conversions or copies;
        the same arithmetic)."""
        self.x = x_new
        P = F @ self.P @ F.T + Q
        self.P = 0.5 * (P + P.T)
        for f in self.factors.values():
            f.sigma = F @ f.sigma
        self._transform_dependent(F)

    def _transform_dependent(self, A):
        """A linear map of our error (propagation, private update, third-party gain) maps each dependent
        part the same way: ``D = A D A^T`` (process and private measurement noise are independent)."""
        for src, D in self.dependent.items():
            self.dependent[src] = A @ D @ A.T

    def dependent_total(self, exclude=None) -> Optional[np.ndarray]:
        """Sum of the dependent parts from every source but ``exclude`` (None when there are none)."""
        parts = [D for src, D in self.dependent.items() if src != exclude]
        return sum(parts[1:], parts[0].copy()) if parts else None

    def bounded_prior(self, peer: int, peer_P, peer_dependent, scales=(1.0, 1.0)):
        """The pair prior covariances that bound the error of Luft et al.'s third-party approximation.

        Our error is ``e_i = a_i + d_i``: a_i's cross-covariances are the factors' (exact or Luft's
        approximation), d_i (covariance ``D_i``, :attr:`dependent` without the part that came from the peer)
        is correlated with the peer's error in an unknown way; likewise d_j (``D_j``, sent by the peer).  The
        true pair covariance is the believed one plus an unknown cross term
        ``X = Cov(d_i, e_j) + Cov(a_i, d_j)``, and since ``[[D_i, Cov(d_i, e_j)], [., P_jj]]`` and
        ``[[P_ii, Cov(a_i, d_j)], [., D_j]]`` are covariances, for any c1, c2 > 0

            [[P_ii, C + X], [., P_jj]] <= [[(1 + c2) P_ii + D_i / c1, C], [C^T, (1 + c1) P_jj + D_j / c2]]

        (the covariance-intersection bound of Julier and Uhlmann applied to the unknown parts, as in split
        covariance intersection, Julier and Uhlmann 2001 / Li and Nashashibi 2013).  c1 = sqrt(tr D_i /
        tr P_jj), c2 = sqrt(tr D_j / tr P_ii^pose) minimise the traces added; ``scales`` multiply them
        (:meth:`receive` keeps the candidate with the smallest posterior).  Without dependent parts the
        priors are returned unchanged (Luft et al.'s update)."""
        Di = self.dependent_total(exclude=peer)
        Dj = None if peer_dependent is None else np.asarray(peer_dependent, float)
        tDi = 0.0 if Di is None else float(np.trace(Di))
        tDj = 0.0 if Dj is None else float(np.trace(Dj))
        peer_P = np.asarray(peer_P, float)
        tPj, tPi = float(np.trace(peer_P)), float(np.trace(self.pose_cov()))
        # a robot whose error is zero (an advanced robot, P = 0) is correlated with nothing: no term
        tDi = tDi if tPj > 1e-12 else 0.0
        tDj = tDj if tPi > 1e-12 else 0.0
        if not (tDi > 0.0 or tDj > 0.0):
            return self.P, peer_P
        c1 = scales[0] * math.sqrt(tDi / tPj) if tDi > 0.0 else 0.0
        c2 = scales[1] * math.sqrt(tDj / tPi) if tDj > 0.0 else 0.0
        Pii = (1.0 + c2) * self.P + (Di / c1 if c1 > 0.0 else 0.0)
        Pjj = (1.0 + c1) * peer_P + (Dj / c2 if c2 > 0.0 else 0.0)
        return Pii, Pjj

    def _best_bound(self, candidates, C, nu, Hi, Hj, R):
        """The bounded prior (of :meth:`bounded_prior`'s candidates) whose posterior pose covariance has the
        smallest trace, as ``(J, Pii, Pjj, C)`` (C made admissible for it); J is None when none is below our current P (fusing would
        only inflate us)."""
        best = None
        sl = list(self.pose_index)
        for Pii, Pjj in candidates:
            C2, _ = admissible_cross(Pii, Pjj, C)
            try:
                J = joint_update(Pii, Pjj, C2, nu, Hi, Hj, R)
            except np.linalg.LinAlgError:
                continue
            tr = float(np.trace(J["Pii"][np.ix_(sl, sl)]))
            if best is None or tr < best[0]:
                best = (tr, J, Pii, Pjj, C2)
        if best is None:
            raise np.linalg.LinAlgError("no bounded prior is positive definite")
        if best[0] >= float(np.trace(self.pose_cov())):
            return None, self.P, candidates[0][1], C
        return best[1:]

    def _update_dependent(self, peer, G, J, Pii_prior, Pjj_prior, C):
        """After a one-sided update with the peer's message: every dependent part maps through Luft's
        third-party gain G, and the part of the peer's error our prior does not explain,
        ``r_j = e_j - C^T P_ii^-1 e_i`` (covariance ``P_jj - C^T P_ii^-1 C``), which enters our state as
        ``-K_i H_j r_j``, is added to the peer's part: its correlation with the robots other than the peer
        is what Luft et al.'s approximation drops.  The total is kept <= P_ii (a part of our error cannot
        be larger than the error)."""
        self._transform_dependent(G)
        Ki, Hj = J["Ki"], J["Hj"]
        try:
            cond = Pjj_prior - C.T @ np.linalg.solve(Pii_prior, C)
        except np.linalg.LinAlgError:
            cond = Pjj_prior
        KH = Ki @ Hj
        Pb = KH @ cond @ KH.T
        Pb = 0.5 * (Pb + Pb.T)
        self.dependent[peer] = self.dependent[peer] + Pb if peer in self.dependent else Pb
        T = self.dependent_total()
        try:
            L = np.linalg.cholesky(J["Pii"])
            M = np.linalg.solve(L, np.linalg.solve(L, T).T)
            lam = float(np.linalg.eigvalsh(0.5 * (M + M.T)).max())
        except np.linalg.LinAlgError:
            lam = 0.0
        if lam > 1.0:
            for src in self.dependent:
                self.dependent[src] = self.dependent[src] / lam

    def absolute_update(self, nu, H, R, gate=math.inf):
        """Private Kalman update with innovation ``nu`` (angle rows already wrapped), ``H`` over the own
        state.  Exact for the factors: ``sigma = (I - K H) sigma``.  Returns ``(status, nis)``."""
        nu, H, R = np.atleast_1d(np.asarray(nu, float)), np.atleast_2d(np.asarray(H, float)), np.atleast_2d(R)
        if not _finite(nu, H, R):
            self.counts[REFUSED_NAN] += 1
            return REFUSED_NAN, math.nan
        HP = H @ self.P
        S = HP @ H.T + R
        S = 0.5 * (S + S.T)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            self.counts[REFUSED_SINGULAR] += 1
            return REFUSED_SINGULAR, math.nan
        w = np.linalg.solve(L, nu)
        nis = float(w @ w)
        if nis > gate * len(nu):
            self.counts[REFUSED_GATE] += 1
            return REFUSED_GATE, nis
        K = np.linalg.solve(S, HP).T
        self.x = self.x + K @ nu
        self._wrap()
        P = self.P - K @ HP
        self.P = 0.5 * (P + P.T)
        A = np.eye(len(self.x)) - K @ H
        for f in self.factors.values():
            f.sigma = A @ f.sigma
        self._transform_dependent(A)
        return OK, nis

    def add_states(self, x_add, P_add) -> list:
        """Append states independent of everything (e.g. a new sensor bias): zero cross-covariance with
        our state and, through zero factor rows, with every other robot.  Returns their indices."""
        x_add = np.atleast_1d(np.asarray(x_add, float))
        n, m = len(self.x), len(x_add)
        self.x = np.concatenate([self.x, x_add])
        P = np.zeros((n + m, n + m))
        P[:n, :n] = self.P
        P[n:, n:] = P_add
        self.P = P
        for f in self.factors.values():
            f.sigma = np.vstack([f.sigma, np.zeros((m, f.sigma.shape[1]))])
        for src, D in self.dependent.items():
            Dn = np.zeros((n + m, n + m))
            Dn[:n, :n] = D
            self.dependent[src] = Dn
        return list(range(n, n + m))

    def remove_states(self, idx):
        """Marginalize states out (exact for a Gaussian: drop their rows and columns everywhere).  The
        pose entries cannot be removed."""
        idx = sorted(set(int(i) for i in idx))
        if set(idx) & set(self.pose_index):
            raise ValueError("the pose cannot be marginalized out")
        keep = [i for i in range(len(self.x)) if i not in idx]
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        for f in self.factors.values():
            f.sigma = f.sigma[keep]
        for src, D in self.dependent.items():
            self.dependent[src] = D[np.ix_(keep, keep)]

    def restart(self, x, P):
        """A reboot: fresh state and prior (independent of every other robot), all factors gone, new epoch."""
        self.x = np.array(x, dtype=float)
        self.P = np.array(P, dtype=float)
        self.factors.clear()
        self._dropped.clear()
        self.dependent.clear()
        self.epoch += 1
        self.counts["restarts"] += 1

    def _wrap(self):
        if self.angle_index is not None:
            self.x[self.angle_index] = float(rel.wrap(self.x[self.angle_index]))

    def _iterate(self, J, nu0, C, peer_pose, peer_P, relinearize, iterations, own_P=None):
        """Iterated EKF of :meth:`receive`.  Returns ``(J, nu_eff)`` such that ``x + K_i nu_eff`` is the
        iterate for our state and J holds the covariance blocks of the last linearisation."""
        peer_pose = np.asarray(peer_pose, float)
        peer_P = np.asarray(peer_P, float)
        xi, xj = self.x.copy(), peer_pose.copy()
        nu_eff = nu0
        for _ in range(int(iterations) - 1):
            xi = self.x + J["Ki"] @ nu_eff
            xj = peer_pose + J["Kj"] @ nu_eff
            try:
                nu, Hi, Hj, R = relinearize(xi, xj)
            except ValueError:
                break
            dxi, dxj = xi - self.x, xj - peer_pose
            if self.angle_index is not None:
                dxi[self.angle_index] = float(rel.wrap(dxi[self.angle_index]))
            dxj[2] = float(rel.wrap(dxj[2]))
            y = np.asarray(nu, float) + np.atleast_2d(Hi) @ dxi + np.atleast_2d(Hj) @ dxj
            try:
                J = joint_update(self.P if own_P is None else own_P, peer_P, C, y, Hi, Hj, R)
            except np.linalg.LinAlgError:
                break
            nu_eff = y
        return J, nu_eff

    def apply_peer_result(self, observer: int, pose_new, P_pose_new):
        """Apply the pair's joint update computed by ``observer`` (its third message): our pose and pose
        covariance become ``pose_new``, ``P_pose_new``; the rest of our state follows through its
        correlation with the pose (``x_r += P_rp P_pp^-1 dx_p``, ``P_rr -= P_rp P_pp^-1 (P_pp - P_pp+) P_pp^-1 P_pr``);
        third-party factors by :func:`third_party_gain`.  Our factor for the observer stays as sent
        (the observer holds the joint posterior's cross term).  Returns the status."""
        pose_new = np.asarray(pose_new, float)
        P_pose_new = np.asarray(P_pose_new, float)
        if not _finite(pose_new, P_pose_new):
            self.counts[REFUSED_NAN] += 1
            return REFUSED_NAN
        i = list(self.pose_index)
        rest = [k for k in range(len(self.x)) if k not in i]
        dx = pose_new - self.x[i]
        if self.angle_index is not None:
            a = i.index(self.angle_index)
            dx[a] = float(rel.wrap(dx[a]))
        Ppp = self.P[np.ix_(i, i)]
        P_new = self.P.copy()
        x_new = self.x.copy()
        x_new[i] = self.x[i] + dx
        if rest:
            try:
                A = np.linalg.solve(Ppp, self.P[np.ix_(i, rest)]).T       # P_rp P_pp^-1
            except np.linalg.LinAlgError:
                self.counts[REFUSED_SINGULAR] += 1
                return REFUSED_SINGULAR
            D = Ppp - P_pose_new
            x_new[rest] = self.x[rest] + A @ dx
            P_new[np.ix_(rest, rest)] = self.P[np.ix_(rest, rest)] - A @ D @ A.T
            P_new[np.ix_(rest, i)] = self.P[np.ix_(rest, i)] - A @ D
            P_new[np.ix_(i, rest)] = P_new[np.ix_(rest, i)].T
        P_new[np.ix_(i, i)] = P_pose_new
        others = [f for l, f in self.factors.items() if l != observer]
        if others:
            G = third_party_gain(self.P, P_new)
            for f in others:
                f.sigma = G @ f.sigma
        self.x = x_new
        self._wrap()
        self.P = 0.5 * (P_new + P_new.T)
        self.counts["fused"] += 1
        return OK

    def _gate_groups(self, groups, m, peer_P, gate):
        """Keep the observation groups whose own NIS against the joint prior is <= gate per row; stack
        them.  Non-finite groups are dropped (counted as NaN).  None when nothing is left."""
        C = self._peek_cross(m)
        keep, kept = [], []
        for k, g in enumerate(groups):
            nu, Hi, Hj, R = (np.atleast_1d(np.asarray(g[0], float)), np.atleast_2d(g[1]), np.atleast_2d(g[2]),
                             np.atleast_2d(g[3]))
            if not _finite(nu, Hi, Hj, R):
                self.counts[REFUSED_NAN] += 1
                continue
            if C is not None and math.isfinite(gate):
                S = (Hi @ self.P @ Hi.T + Hi @ C @ Hj.T + Hj @ C.T @ Hi.T
                     + Hj @ np.asarray(peer_P, float) @ Hj.T + R)
                try:
                    nis = float(nu @ np.linalg.solve(S, nu))
                except np.linalg.LinAlgError:
                    nis = math.inf
                if not nis <= gate * len(nu):
                    self.counts[REFUSED_GATE] += 1
                    continue
            keep.append((nu, Hi, Hj, R))
            kept.append(k)
        return (_stack(keep) if keep else None), kept

    def _peek_cross(self, m):
        """The cross-covariance :meth:`cross_covariance` would resolve, without side effects (None if
        unknown)."""
        saved = (dict(self.factors), set(self._dropped), self.P, dict(self.counts))
        try:
            C, _ = self.cross_covariance(m)
        finally:
            self.factors, self._dropped, self.P, self.counts = saved
        return C

    # -- messages ------------------------------------------------------------------------------------

    def pose(self):
        if self._pose_slice is not None:
            return self.x[self._pose_slice].copy()
        return self.x[list(self.pose_index)]

    def pose_cov(self):
        if self._pose_slice is not None:
            sl = self._pose_slice
            return self.P[sl, sl].copy()
        i = list(self.pose_index)
        return self.P[np.ix_(i, i)]

    def outgoing(self, peer: int) -> FactorMessage:
        """The factor fields of a message to ``peer`` (sent with the current pose and P).  Our factor is
        handed over and replaced by the identity on the pose block (``sigma_ij = E_pose``): from now on
        ``P_ij`` is the receiver's business (it multiplies our old factor into its own)."""
        f = self.factors.get(peer)
        n, d = len(self.x), len(self.pose_index)
        E = np.zeros((n, d))
        E[list(self.pose_index), list(range(d))] = 1.0
        dep = None
        if self.bound_third_party:
            T = self.dependent_total(exclude=peer)
            if T is not None:
                i = list(self.pose_index)
                dep = T[np.ix_(i, i)].copy()
        if f is None:
            msg = FactorMessage(self.id, peer, None, -1, -1, self.epoch, -1, dep)
            self.factors[peer] = Factor(E, 0, -1, -1)
            return msg
        pose_rows = f.sigma[list(self.pose_index)]
        msg = FactorMessage(self.id, peer, pose_rows.copy(), f.version, f.paired_version, self.epoch, f.peer_epoch,
                            dep)
        self.factors[peer] = Factor(E, (f.version + 1) & 0x7FFF, f.paired_version, f.peer_epoch)
        return msg

    def cross_covariance(self, m: FactorMessage):
        """Resolve the cross-covariance of our state with the sender's pose from its message.

        Returns ``(C, status)``: C (n x 3) and OK / PEER_RESTARTED / STALE_FACTOR when it is known
        (zero in the last two), or ``(None, REFUSED_MISMATCH | REFUSED_MISSING)`` when it is not; then
        our covariance has been doubled and our factor dropped (see the module docstring)."""
        s = m.sender
        f = self.factors.get(s)
        n = len(self.x)
        d = len(self.pose_index)
        status = OK
        absorbed_ours = (f is not None and m.sigma is not None and m.paired_version == f.version
                         and m.receiver_epoch == self.epoch)
        if f is not None and f.peer_epoch >= 0 and m.sender_epoch != f.peer_epoch and not absorbed_ours:
            # it restarted (and has not taken our latest factor since): its new prior is independent of us
            del self.factors[s]
            self._dropped.discard(s)
            f = None
            status = PEER_RESTARTED
        theirs = m.sigma
        # -1: the sender made its factor by sending to us before it ever heard from us (any epoch of ours
        # then, so it is stale only if we hold nothing for it, i.e. we restarted since)
        stale = (m.receiver_epoch != self.epoch if m.receiver_epoch >= 0
                 else f is None and s not in self._dropped)
        if theirs is not None and stale:
            theirs = None                           # it refers to our previous life
            status = STALE_FACTOR if status == OK else status
        if f is not None and f.peer_epoch < 0 and f.paired_version < 0 and theirs is None:
            return np.zeros((n, d)), status         # we handed it a fresh factor; it never had one: zero
        if f is None and theirs is None:
            self._dropped.discard(s)
            return np.zeros((n, d)), status
        if (f is not None and theirs is not None and (m.paired_version < 0 or m.paired_version == f.version)
                and (f.paired_version < 0 or f.paired_version == m.version)):
            return f.sigma @ theirs.T, status
        # the versions do not pair: the cross-covariance is unknown
        reason = REFUSED_MISSING if f is None else REFUSED_MISMATCH
        if f is not None or s not in self._dropped:
            self.P = 2.0 * self.P
            self.counts["inflations"] += 1
        self.factors.pop(s, None)
        self._dropped.add(s)
        return None, reason

    def receive(self, m: FactorMessage, peer_pose, peer_P, rows=None, gate=math.inf, peer_update=False,
                relinearize=None, iterations=1, second_order=None):
        """Handle a message from ``m.sender`` (its pose and P, and the factor fields ``m``).

        ``rows``: None to only keep the books (no fusion), or ``(nu, H_own, H_peer, R)`` for our own
        measurement of the sender: innovation (angles wrapped), Jacobians w.r.t. our state (m x n) and
        the sender's pose (m x 3), noise; or a list of such groups (one per observation), each gated on
        its own NIS against the joint prior (``gated`` counts the dropped groups) and the rest fused in
        one update.  Returns ``(status, nis)``; on OK with rows the state is updated (one-sided joint
        update, third-party factors by :func:`third_party_gain`).

        ``relinearize(x_own, peer_pose) -> (nu, H_own, H_peer, R)`` with ``iterations`` > 1: iterated EKF
        (Gauss-Newton on the pair's joint prior): the rows are evaluated again at the joint posterior mean,
        ``x+ = m + K (nu(x) + H (x - m))``, and the covariance is the one of the last linearisation.  A
        single EKF step is badly overconfident when a robot with a large covariance fuses a close-range
        observation (cf. ``co.tcla_update``'s ``iterations``).

        ``second_order(x_own, peer_pose, P_ii, P_jj, C) -> (bias, R_extra)`` (a list with a list of groups):
        the second-order terms of the rows' model for the pair's prior (e.g. :func:`range_bearing_second_order`
        with :func:`relative_position_cov`), evaluated once at the prior mean and the prior the update uses;
        the innovation becomes ``nu - bias`` and the noise ``R + R_extra``, in every iteration too.

        ``peer_update=True``: the two-sided joint update.  The sender's posterior pose and covariance
        (``x_j + K_j nu``, P_jj+) are left in :attr:`peer_result` for a third message to the sender,
        which applies them with :meth:`apply_peer_result`; our new factor is the joint posterior's P_ij+.
        """
        self.peer_result = None
        self.last_gain = None
        if isinstance(rows, list):
            rows, kept = self._gate_groups(rows, m, peer_P, gate)
            if isinstance(relinearize, list):           # one function per group: stack the kept ones
                fns = [relinearize[k] for k in kept]
                relinearize = (lambda xi, xj: _stack([f(xi, xj) for f in fns])) if fns else None
            if isinstance(second_order, list):
                second_order = _stack_second_order([second_order[k] for k in kept])
            if rows is None:                         # every observation gated: keep the books only
                st, _ = self.receive(m, peer_pose, peer_P, None)
                return (REFUSED_GATE if st == OK else st), math.nan
        s = m.sender
        if not _finite(peer_pose, peer_P) or (m.sigma is not None and not _finite(m.sigma)):
            self.counts[REFUSED_NAN] += 1
            return REFUSED_NAN, math.nan
        C, status = self.cross_covariance(m)
        if status in (PEER_RESTARTED, STALE_FACTOR):
            self.counts[status] += 1
        if C is None:
            self.counts[status] += 1
            return status, math.nan
        Pii_prior, Pjj_prior = self.P, np.asarray(peer_P, float)
        candidates = None
        R_extra = 0.0
        if rows is not None and self.bound_third_party:
            first = self.bounded_prior(s, Pjj_prior, m.dependent)
            if first[0] is not self.P:
                candidates = [first] + [self.bounded_prior(s, Pjj_prior, m.dependent, sc)
                                        for sc in BOUND_SCALES if sc != (1.0, 1.0)]
                Pii_prior, Pjj_prior = first
        if rows is not None:
            C, clipped = admissible_cross(Pii_prior, Pjj_prior, C)
            self.counts["cross_clipped"] += int(clipped)
            if second_order is not None:
                terms = second_order(self.x.copy(), np.asarray(peer_pose, float), Pii_prior, Pjj_prior, C)
                R_extra = np.atleast_2d(np.asarray(terms[1], float))
                rows, relinearize = _with_second_order(rows, relinearize, terms)
        new_factor = C
        nis = math.nan
        fused = False
        if rows is not None:
            nu, Hi, Hj, R = (np.atleast_1d(np.asarray(rows[0], float)), np.atleast_2d(rows[1]),
                             np.atleast_2d(rows[2]), np.atleast_2d(rows[3]))
            if not _finite(nu, Hi, Hj, R):
                self.counts[REFUSED_NAN] += 1
                status = REFUSED_NAN
            else:
                try:
                    if candidates is None:
                        J = joint_update(Pii_prior, Pjj_prior, C, nu, Hi, Hj, R)
                    else:
                        J, Pii_prior, Pjj_prior, C = self._best_bound(candidates, C, nu, Hi, Hj, R)
                except np.linalg.LinAlgError:
                    J = None
                    self.counts[REFUSED_SINGULAR] += 1
                    status = REFUSED_SINGULAR
                if J is None and candidates is not None and status != REFUSED_SINGULAR:
                    self.counts[BOUND_NO_GAIN] += 1   # the bound leaves nothing to gain: keep the books only
                    status = BOUND_NO_GAIN
                if J is not None:
                    nis = J["nis"]
                    if nis > gate * len(nu):
                        self.counts[REFUSED_GATE] += 1
                        status = REFUSED_GATE
                        J = None
                if J is not None and relinearize is not None and iterations > 1:
                    J, nu = self._iterate(J, nu, C, peer_pose, Pjj_prior, relinearize, iterations, Pii_prior)
                if J is not None:
                    others = [f for l, f in self.factors.items() if l != s]
                    G = None
                    if others or self.bound_third_party:
                        G = third_party_gain(Pii_prior, J["Pii"])
                    for f in others:
                        f.sigma = G @ f.sigma
                    if self.bound_third_party:
                        self._update_dependent(s, G, J, Pii_prior, Pjj_prior, C)
                    self.x = self.x + J["Ki"] @ nu
                    self._wrap()
                    self.P = J["Pii"]
                    # the sensor's noise (the second-order term models the linearisation, not the sensor)
                    self.last_gain = (J["Ki"], J["Hi"], J["Hj"], J["R"] - R_extra)
                    fused = True
                    # the same cross term whether or not the peer applies its half (optimal gains)
                    new_factor = J["Pij"]
                    if peer_update:
                        xj = np.asarray(peer_pose, float) + J["Kj"] @ nu
                        if self.angle_index is not None:
                            xj[2] = float(rel.wrap(xj[2]))
                        self.peer_result = (xj, J["Pjj"])
        old = self.factors.get(s)
        ver = 0 if old is None else old.version
        self.factors[s] = Factor(new_factor, ver, (m.version + 1) & 0x7FFF if m.sigma is not None else 0,
                                 m.sender_epoch)
        self._dropped.discard(s)
        self.counts["fused" if fused else "absorbed"] += 1
        return (OK if fused or rows is None else status), nis


# ---------------------------------------------------------------------------------------------------
# measurement rows
# ---------------------------------------------------------------------------------------------------

def range_bearing_rows(pose_i, pose_j, rho, phi, var_rho, var_phi, n=3, pose_index=(0, 1, 2)):
    """Robot i's range/bearing (7.1) of robot j as rows for :meth:`LuftRobot.receive`:
    ``(nu, H_i (2 x n), H_j (2 x 3), R)`` with the bearing innovation wrapped."""
    h, H1, H2 = rel.own_rb_model(np.asarray(pose_i, float), np.asarray(pose_j, float))
    nu = np.array([rho - h[0], float(rel.wrap(phi - h[1]))])
    Hi = np.zeros((2, n))
    Hi[:, list(pose_index)] = H1
    return nu, Hi, H2, np.diag([var_rho, var_phi])


def relative_position_cov(Pii, Pjj, C, pose_index=(0, 1, 2)):
    """Covariance of the error of ``p_j - p_i`` (the pair's relative position) from the joint prior:
    ``P_ii,xy + P_jj,xy - C_xy - C_xy^T`` (C: own state x peer pose)."""
    a = list(pose_index[:2])
    Cxy = np.asarray(C, float)[np.ix_(a, [0, 1])]
    Prel = np.asarray(Pii, float)[np.ix_(a, a)] + np.asarray(Pjj, float)[:2, :2] - Cxy - Cxy.T
    return 0.5 * (Prel + Prel.T)


def range_bearing_hessians(d):
    """Hessians of the range ``|d|`` and of the bearing's ``atan2(d_y, d_x)`` with respect to the relative
    position ``d = p_j - p_i`` (2 x 2 each).  (7.1) depends on the headings only linearly (``- theta_i``),
    so these are its only second derivatives."""
    dx, dy = float(d[0]), float(d[1])
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    u = np.array([dx, dy]) / r
    H_rho = (np.eye(2) - np.outer(u, u)) / r
    H_phi = np.array([[2.0 * dx * dy, dy * dy - dx * dx], [dy * dy - dx * dx, -2.0 * dx * dy]]) / (q * q)
    return H_rho, H_phi


def range_bearing_second_order(pose_obs, pose_tgt, P_rel):
    """The second-order terms of the range/bearing (7.1) of the target seen from the observer, for a
    relative-position error of covariance ``P_rel`` (:func:`relative_position_cov`): the second-order EKF
    of Bar-Shalom, Li and Kirubarajan, "Estimation with Applications to Tracking and Navigation" (2001),
    §10.3.3.  Returns ``(bias, R_extra)``: ``bias_k = tr(Hs_k P_rel) / 2`` (the mean of h's error beyond
    the first order) and ``R_extra_kl = tr(Hs_k P_rel Hs_l P_rel) / 2`` (its covariance), Hs_k the
    Hessians of :func:`range_bearing_hessians`.  The Jacobian rows see the relative position along a line;
    the measurement's level sets are circles and rays, so with ``sqrt(P_rel)`` comparable to the range a
    first-order update is far too sure (it ignores the curvature ``P_rel / rho``)."""
    d = np.asarray(pose_tgt, float)[:2] - np.asarray(pose_obs, float)[:2]
    Hs = range_bearing_hessians(d)
    P_rel = np.asarray(P_rel, float)
    HP = [H @ P_rel for H in Hs]
    bias = 0.5 * np.array([np.trace(M) for M in HP])
    R_extra = 0.5 * np.array([[np.sum(A * B.T) for B in HP] for A in HP])
    return bias, 0.5 * (R_extra + R_extra.T)


def centralized_update(x, P, nu, H, R):
    """Reference: the centralized Kalman update of the stacked team state (tests)."""
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    Pn = P - K @ S @ K.T
    return x + K @ nu, 0.5 * (Pn + Pn.T), K


def consider_update(x, P, nu, H, R, rows_updated: Sequence[int]):
    """Reference for the one-sided update: the centralized filter in which only the state entries
    ``rows_updated`` are corrected (the optimal gain for them, zero for the rest), with the exact joint
    covariance of that estimator (Joseph form over the team state)."""
    S = H @ P @ H.T + R
    K = np.zeros((P.shape[0], len(nu)))
    r = list(rows_updated)
    K[r] = np.linalg.solve(S, H @ P[:, r]).T
    A = np.eye(P.shape[0]) - K @ H
    Pn = A @ P @ A.T + K @ R @ K.T
    return x + K @ nu, 0.5 * (Pn + Pn.T)
