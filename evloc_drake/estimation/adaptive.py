"""Adaptive noise for robots whose sensors differ from the configured noise (``filter.adaptive_noise``).

Off by default. Four estimators, each fed by data that identifies what it estimates:

* **Local R_v, redundant channels** (:class:`RedundantChannelsR`). The yaw rate is measured three
  times (encoders, gyro, compass: rows of ``H_v`` that read the same state). Over a sliding window
  of N steps the mean square of the pairwise differences ``V_ij = mean((z_i - z_j)^2)`` does not
  contain the state, so Grubbs' estimator for three instruments measuring the same quantity
  (F. E. Grubbs, "On estimating precision of measuring instruments and product variability",
  JASA 43, 1948; the "three-cornered hat")

      R_i = (V_ij + V_ik - V_jk) / 2

  gives each channel's variance independently of Q. A channel read by one sensor only (the speed
  v) keeps its configured variance: without redundancy its noise cannot be told from the process
  noise.

* **The gyro's white noise for the motion model** (:class:`GyroWhiteNoise`). The odometry error
  model's white heading increment needs the gyro's white rate noise, not Grubbs' gyro variance (which
  also holds the sampling gap between the gyro's instantaneous sample and the encoders' step mean,
  0.137 rad/s at x1 against a true 0.02). The gyro sample is compared with the encoders' rate
  interpolated to its instant, differenced at lag one, and the predicted slip and count rounding are
  subtracted; it feeds ``MotionNoiseKernel.set_yaw_noise``.

* **Pose process noise, from the global fixes** (:class:`InnovationScale`). Covariance matching on
  the global innovation (Mehra 1972; the windowed estimator of Mohamed & Schwarz 1999, J. Geodesy
  73:193-203) with one scalar unknown, the factor ``alpha`` on the pose covariance growth
  (process-noise scaling, as in Ding, Wang, Rizos & Kinlyside 2007, J. Navigation 60:517-529):
  over the last N fixes j with (x, y) innovation ``nu_j``, prior ``P_j`` (built with the factor
  ``alpha_j`` in use then) and fix covariance ``R_j``, ``alpha`` solves

      (1/N) sum_j nu_j^T (alpha / alpha_j P_j + R_j)^-1 nu_j = 2,

  the normalised innovation squared (NIS) at its expectation (alpha in [1, 100]). The local step
  then scales the pose block's growth ``D = P_p,kernel - P_p``: ``P_p <- P_p,kernel + (alpha - 1) D+``
  with ``D+`` its positive semi-definite part (:func:`psd_part`), so P_p stays positive.

* **The fix's heading variance** (:class:`HeadingScale`): the same matching on the heading innovation
  of fixes that carry a heading (the camera), a scale ``beta_th`` of their heading variance.

Why not Sage-Husa's ``R = E[nu nu^T] - H P^- H^T`` on the local innovations (this module's first
version): with the Table 8.1 Q_v (far above how the true yaw rate changes in 50 ms), ``H P^- H^T``
is larger than the innovation's spread, so R came out negative and sat at its floor (the
known Q/R confusion and loss of positive definiteness); the smaller R_v shrank P_v, so the pose
covariance grew more slowly, the event fired later, and EBGC at x3 noise had mean NEES 12.8 instead
of 7.1. The global R_p is not adapted separately: with one fix per event and the prior at the
event of about the same size each time (the trigger fires at a fixed ellipse area), a scale on R_p
and one on P_p cannot be told apart from the innovations; ``alpha`` absorbs both. Every
innovation enters ``alpha``, gated fixes too (only accepted ones would bias it low), each
capped at ``nis_cap``.
"""
from __future__ import annotations

import math

import numpy as np

from evloc_drake.models.sensors import NO_HEADING_VAR

__all__ = ["RedundantChannelsR", "GyroWhiteNoise", "InnovationScale", "HeadingScale", "redundant_groups", "psd_part",
           "AdaptiveNoiseKernel"]


def redundant_groups(H) -> list:
    """Row groups of ``H`` that read one state each (unit rows on the same column), 3 or more rows."""
    H = np.asarray(H, dtype=float)
    groups = {}
    for i, row in enumerate(H):
        nz = np.flatnonzero(row)
        if len(nz) == 1 and row[nz[0]] == 1.0:
            groups.setdefault(int(nz[0]), []).append(i)
    return [g for g in groups.values() if len(g) >= 3]


class RedundantChannelsR:
    """Windowed Grubbs estimate of the variance of each of the channels in ``groups``.

    ``R0``: configured variances (vector, or diagonal matrix) of all channels; ``groups``: lists of
    >= 3 channel indices measuring one quantity (:func:`redundant_groups`); ``window``: N steps;
    ``min_samples``: steps before the estimate replaces R0; ``floor``/``ceil``: bounds relative to
    R0. Channels outside the groups keep R0. A non-finite sample is skipped and counted.
    """

    def __init__(self, R0, groups, window: int = 400, min_samples: int = 50, floor: float = 0.01,
                 ceil: float = 1e3):
        r = np.asarray(R0, dtype=float)
        r = np.diag(r) if r.ndim == 2 else r.reshape(-1)
        if not (np.all(np.isfinite(r)) and np.all(r > 0)):
            raise ValueError("R0 must be positive and finite")
        if int(window) < 2 or not (1 <= int(min_samples) <= int(window)):
            raise ValueError("need window >= 2 and 1 <= min_samples <= window")
        if not (0.0 < floor <= 1.0 <= ceil):
            raise ValueError("need 0 < floor <= 1 <= ceil")
        self.groups = [list(map(int, g)) for g in groups]
        if any(len(g) < 3 or min(g) < 0 or max(g) >= len(r) for g in self.groups):
            raise ValueError("each group needs >= 3 channel indices of R0")
        self.R0 = r.copy()
        self.r = r.copy()
        self._lo, self._hi = floor * r, ceil * r
        self.window, self.min_samples = int(window), int(min_samples)
        # pairwise differences, in the order of self._pairs
        self._pairs = [(g[a], g[b]) for g in self.groups for a in range(len(g)) for b in range(a + 1, len(g))]
        self._ia = np.array([p[0] for p in self._pairs], dtype=int)
        self._ib = np.array([p[1] for p in self._pairs], dtype=int)
        self._ring = np.zeros((self.window, len(self._pairs)))
        self._head = 0
        self.count = 0            # samples in the window (<= window)
        self.steps = 0
        self.skipped = 0

    def update(self, z) -> np.ndarray:
        """One step with the measurement vector ``z``; returns the adapted variances."""
        z = np.asarray(z, dtype=float).reshape(-1)
        if z.shape != self.r.shape or not np.all(np.isfinite(z)):
            self.skipped += 1
            return self.r
        d = z[self._ia] - z[self._ib]
        self._ring[self._head] = d * d
        self._head = (self._head + 1) % self.window
        self.count = min(self.count + 1, self.window)
        self.steps += 1
        if self.count >= self.min_samples:
            V = self._ring.sum(axis=0) / self.count          # mean over the samples held
            v = dict(zip(self._pairs, V))
            r = self.R0.copy()
            for g in self.groups:
                for i in g:
                    others = [j for j in g if j != i]
                    # mean over the pairs (j, k) of the others: (V_ij + V_ik - V_jk) / 2
                    acc, n = 0.0, 0
                    for a in range(len(others)):
                        for b in range(a + 1, len(others)):
                            j, k = others[a], others[b]
                            acc += 0.5 * (v[tuple(sorted((i, j)))] + v[tuple(sorted((i, k)))]
                                          - v[tuple(sorted((j, k)))])
                            n += 1
                    r[i] = acc / n
            self.r = np.clip(r, self._lo, self._hi)
        return self.r

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r)

    @property
    def state_size(self) -> int:
        return self.r.shape[0] + 4 + self._ring.size

    def get_state(self) -> np.ndarray:
        return np.concatenate([self.r, [self._head, self.count, self.steps, self.skipped], self._ring.reshape(-1)])

    def set_state(self, v) -> None:
        v = np.asarray(v, dtype=float)
        m = self.r.shape[0]
        self.r = v[:m].copy()
        self._head, self.count, self.steps, self.skipped = (int(x) for x in v[m:m + 4])
        self._ring = v[m + 4:m + 4 + self._ring.size].reshape(self._ring.shape).copy()


class GyroWhiteNoise:
    """The gyro's white rate noise, the term of the odometry error model that does not telescope in the
    heading (``gyro_noise_sigma``), from the gyro-encoder pair with the sampling gap cancelled.

    Grubbs' variance of the gyro channel (:class:`RedundantChannelsR`) is the local KF's R, but not the
    gyro's white noise: it also holds the sampling gap between the gyro's instantaneous sample and the
    encoders' step mean (:func:`~evloc_drake.models.sensors.step_means_at_boundary`; 0.137 rad/s on the x1
    square, against a true 0.02). Here the gyro sample at t_k is compared with the encoders' rate at t_k
    interpolated from the four step means around it (two steps late; exact for a rate cubic in time):

        d_k = w_gyr,k - step_means_at_boundary(w_enc,k-1 .. w_enc,k+2) = n_k + s_k + e_k + c_k

    with n_k the gyro's white noise, s_k the step's wheel slip as the gyro sees it (the encoders do not),
    e_k the encoders' count rounding and c_k what changes slowly: the gyro bias and the calibration errors'
    share (a radius, track or steering error scales the encoders' rate; on the weaving Ackermann robot it
    held 1e-3 (rad/s)^2 of Var(d), 2.4x the gyro's). The difference at lag one cancels c_k, and

        sigma_g^2 = mean((d_k - d_{k-1})^2) / 2 - mean(pred)

    with ``pred`` (the caller's ``encoder_yaw_rate_variance`` of the step, :mod:`~evloc_drake.models.odometry_error`)
    the slip and rounding part of ``(d_k - d_{k-1})^2 / 2`` predicted from the sensors' and the odometry
    error model's own terms: the moment method of covariance matching (Mehra 1972) with the known parts of
    the channel difference removed. The moments are exponentially weighted over ``window`` samples (O(1)
    memory, as on the NXT). The result is clipped to ``[prior^2, ceil prior^2]``: like
    :class:`InnovationScale` the adaptation adds what the model lacks and never removes the configured
    noise (a slip prior larger than the robot's slip would otherwise take it below). It stays at the
    prior for the first ``min_samples`` samples. A non-finite sample is skipped and counted; it and a step
    without rates (:meth:`break_pair`) restart the stencil."""

    def __init__(self, prior_sigma: float, window: int = 2000, min_samples: int = 200, ceil: float = 100.0):
        from evloc_drake.models.sensors import BOUNDARY_WEIGHTS
        if not (math.isfinite(prior_sigma) and prior_sigma > 0.0):
            raise ValueError("prior_sigma must be positive and finite")
        if int(window) < 2 or not (1 <= int(min_samples) <= int(window)) or not ceil >= 1.0:
            raise ValueError("need window >= 2, 1 <= min_samples <= window and ceil >= 1")
        self._wts = tuple(float(w) for w in BOUNDARY_WEIGHTS)
        self.prior_var = float(prior_sigma) ** 2
        self.window, self.min_samples, self.ceil = int(window), int(min_samples), float(ceil)
        self.var = self.prior_var         # the estimate in use (clipped)
        self.raw = float("nan")           # mean(delta^2)/2 - mean(pred), unclipped
        self.count = 0
        self.skipped = 0
        self._m2 = self._mp = 0.0
        self._hist = []                   # the last 3 steps' (w_gyr, w_enc, pred), oldest first
        self._dprev = None                # (d, pred) of the previous stencil

    @staticmethod
    def rounding_weights():
        """Weights on the step means of ``(d_k - d_{k-1}) / sqrt(2)`` (for the rounding part of ``pred``)."""
        from evloc_drake.models.sensors import BOUNDARY_WEIGHTS
        w = np.asarray(BOUNDARY_WEIGHTS, dtype=float)
        return tuple((np.r_[w, 0.0] - np.r_[0.0, w]) / math.sqrt(2.0))

    @property
    def sigma(self) -> float:
        return math.sqrt(self.var)

    def update(self, w_enc: float, w_gyr: float, pred: float) -> float:
        """One step's encoder and gyro yaw rates and ``pred``, the predicted slip and rounding variance of
        the step [(rad/s)^2] (see the class docstring); returns the variance in use."""
        if not (math.isfinite(w_enc) and math.isfinite(w_gyr) and math.isfinite(pred) and pred >= 0.0):
            self.skipped += 1
            self.break_pair()
            return self.var
        h = self._hist
        if len(h) == 3:
            a, b, c, e = self._wts
            d = h[1][0] - (a * h[0][1] + b * h[1][1] + c * h[2][1] + e * w_enc)
            if self._dprev is not None:
                d0, p0 = self._dprev
                self.count += 1
                k = 1.0 / min(self.count, self.window)
                self._m2 += k * (0.5 * (d - d0) ** 2 - self._m2)
                self._mp += k * (0.5 * (h[1][2] + p0) - self._mp)
                self.raw = self._m2 - self._mp
                if self.count >= self.min_samples:
                    self.var = min(max(self.raw, self.prior_var), self.ceil * self.prior_var)
            self._dprev = (d, h[1][2])
            h.pop(0)
        h.append((float(w_gyr), float(w_enc), float(pred)))
        return self.var

    def break_pair(self) -> None:
        """A step without encoder and gyro rates (missing velocity): the stencil starts again."""
        self._hist = []
        self._dprev = None

    @property
    def state_size(self) -> int:
        return 19

    def get_state(self) -> np.ndarray:
        h = [v for t in self._hist for v in t] + [0.0] * (9 - 3 * len(self._hist))
        dp = self._dprev if self._dprev is not None else (0.0, 0.0)
        return np.array([self.var, self.raw, self.count, self.skipped, self._m2, self._mp,
                         float(self._dprev is not None), *dp, len(self._hist)] + h, dtype=float)

    def set_state(self, v) -> None:
        v = np.asarray(v, dtype=float)
        self.var, self.raw = float(v[0]), float(v[1])
        self.count, self.skipped = int(v[2]), int(v[3])
        self._m2, self._mp = float(v[4]), float(v[5])
        self._dprev = (float(v[7]), float(v[8])) if v[6] else None
        n = int(v[9])
        self._hist = [tuple(float(x) for x in v[10 + 3 * i:13 + 3 * i]) for i in range(n)]


class _WindowedMatching:
    """The window shared by :class:`InnovationScale` and :class:`HeadingScale`: a ring of the last
    ``window`` fixes' terms, a log grid over ``[1, hi]`` with ``grid`` points per decade, and the
    Gaussian matching objective (mean of ``log det S_j + min(cap, NIS_j)``) with its one-decade
    log-normal prior on each scale. ``SCALARS`` names the float attributes kept in the state vector."""

    WIDTH = 0
    SCALARS: tuple = ()

    def __init__(self, window: int, min_fixes: int, hi: float, grid: int, nis_cap: float, dof: int):
        if int(window) < 1 or not (1 <= int(min_fixes) <= int(window)):
            raise ValueError("need window >= 1 and 1 <= min_fixes <= window")
        if not hi >= 1.0 or int(grid) < 1 or not nis_cap > dof:
            raise ValueError(f"need hi >= 1, grid >= 1 and nis_cap > {dof}")
        self.window, self.min_fixes, self.nis_cap = int(window), int(min_fixes), float(nis_cap)
        self.hi = float(hi)
        n = max(2, int(round(math.log10(self.hi) * int(grid))) + 1)
        self._grid = np.logspace(0.0, math.log10(self.hi), n)
        self.g_acc = 0.0          # model growth since the last fix (the kernel adds to it)
        self.infl_acc = 0.0       # adaptive growth added since the last fix
        self._buf = np.zeros((self.window, self.WIDTH))
        self._head = 0
        self.count = 0
        self.fixes = 0
        self.skipped = 0

    def _push(self, row) -> bool:
        """Store one fix's terms; True once the window holds ``min_fixes``."""
        self._buf[self._head] = row
        self._head = (self._head + 1) % self.window
        self.count = min(self.count + 1, self.window)
        self.fixes += 1
        return self.count >= self.min_fixes

    def _matching_objective(self, det, nis, *scales):
        """Mean negative log-likelihood over the window (``det``, ``nis``: arrays over its fixes on the last
        axis) plus the log-normal prior on ``scales``."""
        nis = np.where(det > 0.0, np.minimum(nis, self.nis_cap), self.nis_cap)
        ll = np.where(det > 0.0, np.log(np.where(det > 0.0, det, 1.0)) + nis, np.inf).mean(axis=-1)
        prior = sum(np.log(sc) ** 2 for sc in scales) / (2.0 * math.log(10.0) ** 2 * self.count)
        return ll + prior

    @property
    def state_size(self) -> int:
        return len(self.SCALARS) + 4 + self._buf.size

    def get_state(self) -> np.ndarray:
        return np.concatenate([[getattr(self, a) for a in self.SCALARS],
                               [self._head, self.count, self.fixes, self.skipped], self._buf.reshape(-1)])

    def set_state(self, v) -> None:
        v = np.asarray(v, dtype=float)
        k = len(self.SCALARS)
        for a, x in zip(self.SCALARS, v[:k]):
            setattr(self, a, float(x))
        self._head, self.count, self.fixes, self.skipped = (int(x) for x in v[k:k + 4])
        self._buf = v[k + 4:k + 4 + self._buf.size].reshape(self._buf.shape).copy()


class InnovationScale(_WindowedMatching):
    """Windowed maximum-a-posteriori covariance matching of the global innovations (module docstring):
    the scale ``alpha`` of the pose growth and ``beta`` of the fix covariance.

    For fix j the stored terms are the (x, y) innovation ``nu_j``, the prior without the adaptive
    growth ``P0_j``, the model's growth since the previous fix ``g_j`` (half the trace of its PSD
    parts, a scalar) and the sensor's covariance ``R_j``; the hypothesis ``(alpha, beta)`` predicts
    ``S_j = P0_j + (alpha - 1) g_j I + beta R_j``. The estimate minimises the window's mean of
    ``log det S_j + min(cap, nu_j^T S_j^-1 nu_j)`` (Gaussian likelihood) plus a log-normal prior of
    one decade on each scale, ``((ln alpha)^2 + (ln beta)^2) / (2 ln(10)^2 N)``, which decides
    between scales the window cannot tell apart (a GPS whose R dwarfs P says nothing about alpha),
    on a log grid over ``[1, hi]`` (the adaptation adds what the model lacks, up to 10x in standard
    deviation, and never removes the configured noise, which comes from calibration priors).

    ``window``: fixes kept; ``min_fixes``: fixes before the scales leave 1; ``grid``: grid points per
    decade; ``nis_cap``: cap on each fix's NIS (a kidnapping or an outlier must not dominate).
    """

    DOF = 2
    WIDTH = 9                 # per fix: nu0, nu1, P0 (xx, xy, yy), g, R (xx, xy, yy)
    SCALARS = ("alpha", "beta", "g_acc", "infl_acc")

    def __init__(self, window: int = 15, min_fixes: int = 3, hi: float = 100.0, grid: int = 10,
                 nis_cap: float = 50.0):
        super().__init__(window, min_fixes, hi, grid, nis_cap, self.DOF)
        self.alpha = self.beta = 1.0

    def _terms(self, alpha, beta):
        al = np.asarray(alpha, dtype=float)[..., None] - 1.0
        be = np.asarray(beta, dtype=float)[..., None]
        w = self._buf[:self.count]
        a = w[:, 2] + al * w[:, 5] + be * w[:, 6]
        b = w[:, 3] + be * w[:, 7]
        d = w[:, 4] + al * w[:, 5] + be * w[:, 8]
        det = a * d - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            nis = (d * w[:, 0] ** 2 - 2.0 * b * w[:, 0] * w[:, 1] + a * w[:, 1] ** 2) / det
        return det, np.where(det > 0.0, np.minimum(nis, self.nis_cap), self.nis_cap)

    def objective(self, alpha, beta):
        """Mean negative log-likelihood of the window plus the prior term; arrays broadcast."""
        return self._matching_objective(*self._terms(alpha, beta), alpha, beta)

    def mean_nis(self, alpha: float = 1.0, beta: float = 1.0) -> float:
        """Mean capped NIS of the window under the scales ``(alpha, beta)``."""
        return float(self._terms(alpha, beta)[1].mean())

    def observe(self, nu, P0, g, R):
        """One fix: ``nu`` (x, y innovation), ``P0`` the prior without the adaptive growth, ``g`` the
        model's growth since the previous fix, ``R`` the sensor's covariance (unscaled). Returns
        ``(alpha, beta)``."""
        nu = np.asarray(nu, dtype=float).reshape(-1)[:2]
        P0 = np.asarray(P0, dtype=float)[:2, :2]
        R = np.asarray(R, dtype=float)[:2, :2]
        g = float(g)
        if nu.shape != (2,) or not (np.all(np.isfinite(nu)) and np.all(np.isfinite(P0)) and np.all(np.isfinite(R))
                                    and math.isfinite(g) and g >= 0.0):
            self.skipped += 1
            return self.alpha, self.beta
        if self._push((nu[0], nu[1], P0[0, 0], 0.5 * (P0[0, 1] + P0[1, 0]), P0[1, 1], g,
                       R[0, 0], 0.5 * (R[0, 1] + R[1, 0]), R[1, 1])):
            G = self._grid
            L = self.objective(G[:, None], G[None, :])
            i, j = np.unravel_index(int(np.argmin(L)), L.shape)
            self.alpha, self.beta = float(G[i]), float(G[j])
        return self.alpha, self.beta


class HeadingScale(_WindowedMatching):
    """The scale ``beta_th`` of a global fix's heading variance, from the heading innovations: windowed
    maximum-likelihood covariance matching with the one-decade log-normal prior of :class:`InnovationScale`
    (Mehra 1972, Mohamed & Schwarz 1999), in which each hypothesis is a 1-D heading filter re-run over the
    window (the maximum-likelihood method of Mehra 1972, section 5: the innovations' likelihood under the
    filter the hypothesis gives).

    Fix j stores its heading innovation ``nu_j`` (wrapped), the heading prior without the adaptive growth
    ``p0_j``, the model's heading growth since the previous fix ``g_j``, the sensor's heading variance
    ``r_j`` and, once fused (:meth:`note_correction`), the heading correction ``dth_j`` the filter applied.
    The heading is integrated between fixes, so a filter run with ``(alpha, beta_th)`` differs from the one
    that ran by an offset ``delta`` that changes only at fixes. Over the window, oldest first:

        p_h = post_h + alpha g_j   (the first fix: p0_j + (alpha - 1) g_j),   s_j = p_h + beta_th r_j,
        nu_h = nu_j - delta,   k = p_h / s_j,   post_h = (1 - k) p_h,   delta += k nu_h - dth_j,

    (a fix that reset the pose, a kidnap re-initialisation or (8.2): ``post_h = beta_th r_j``, ``delta = 0``)

    and the objective is the mean of ``log s_j + min(cap, nu_h^2 / s_j)``. Its first form,
    ``s_j = p0_j + (alpha - 1) g_j + beta_th r_j``, left out that a larger ``beta_th`` also leaves a larger
    posterior: where the prior at the event dwarfs ``r`` (Table 8.1's camera heading r = 1e-5 rad^2 against
    p0 ~ 1e-3) a camera 90x noisier than configured changed s by 60 %, the estimate stayed near 1 for most
    of a run, and each fix left the heading with a tenth of its true error (x3 double square: heading NEES
    5.1, 2-D NEES 6.6). With the posterior in the hypothesis the same camera changes s by about 2x.
    ``alpha`` is the position's scale (the pose growth has one scale). A fix without a heading (GPS) is not
    observed; a fix the gate refused (no :meth:`note_correction`) counts in the likelihood but moves
    neither filter. The re-run is 1-D: the real correction also moves the heading through its covariance
    with the position, and ``g_j`` is the PSD part's heading growth, which can exceed the heading's own
    (both approximations, not measured as a bias of ``beta_th``)."""

    WIDTH = 6                 # per fix: nu, p0, g, r, dth, fused (0 no, 1 Kalman update, 2 pose reset)
    SCALARS = ("beta", "g_acc", "infl_acc", "pending")

    def __init__(self, window: int = 15, min_fixes: int = 3, hi: float = 100.0, grid: int = 10,
                 nis_cap: float = 25.0):
        super().__init__(window, min_fixes, hi, grid, nis_cap, 1)
        self.beta = 1.0
        self.pending = 0.0        # 1: the last fix observed awaits its correction

    def _chronological(self):
        n = self.count
        return self._buf[(self._head - n + np.arange(n)) % self.window]

    def objective(self, beta, alpha: float = 1.0):
        """Mean negative log-likelihood of the window under the re-run heading filter, plus the prior term
        on ``beta``; ``beta`` is a scalar or a 1-D array."""
        w = self._chronological()
        b = np.atleast_1d(np.asarray(beta, dtype=float))
        s_all = np.empty((b.size, len(w)))
        nis_all = np.empty_like(s_all)
        post, delta = None, np.zeros_like(b)
        for j, (nu, p0, g, r, dth, fused) in enumerate(w):
            p = p0 + (alpha - 1.0) * g + np.zeros_like(b) if post is None else post + alpha * g
            s = p + b * r
            nu_h = np.arctan2(np.sin(nu - delta), np.cos(nu - delta))
            s_all[:, j] = s
            with np.errstate(divide="ignore", invalid="ignore"):
                nis_all[:, j] = nu_h * nu_h / s
                k = np.where(s > 0.0, p / s, 0.0)
            if fused == 2.0:              # the pose was reset to the fix
                post, delta = b * r, np.zeros_like(b)
            elif fused:
                post, delta = (1.0 - k) * p, delta + k * nu_h - dth
            else:
                post = p
        out = self._matching_objective(s_all, nis_all, b)
        return out if np.ndim(beta) else float(out[0])

    def observe(self, nu: float, p0: float, g: float, r: float, alpha: float = 1.0) -> float:
        self.pending = 0.0
        vals = (float(nu), float(p0), float(g), float(r))
        if not (all(math.isfinite(v) for v in vals) and g >= 0.0 and r > 0.0):
            self.skipped += 1
            return self.beta
        nu = math.atan2(math.sin(vals[0]), math.cos(vals[0]))
        ready = self._push((nu, vals[1], vals[2], vals[3], 0.0, 0.0))
        self.pending = 1.0
        if ready:
            L = self.objective(self._grid, alpha)
            self.beta = float(self._grid[int(np.argmin(L))])
        return self.beta

    def note_correction(self, dth: float, reset: bool = False) -> None:
        """The heading correction (posterior minus prior, wrapped) the filter applied for the fix last
        observed, ``reset`` if the fix replaced the pose (re-initialisation, (8.2)); nothing if that fix
        was not observed. A non-finite value is skipped and counted."""
        if not self.pending:
            return
        self.pending = 0.0
        d = float(dth)
        if not math.isfinite(d):
            self.skipped += 1
            return
        row = (self._head - 1) % self.window
        self._buf[row, 4] = math.atan2(math.sin(d), math.cos(d))
        self._buf[row, 5] = 2.0 if reset else 1.0


class _AdaptiveState:
    """The estimators' state as one vector (the filter LeafSystem keeps it as discrete state)."""

    def __init__(self, r_est: RedundantChannelsR, scale: InnovationScale, gyro: GyroWhiteNoise | None = None,
                 heading: HeadingScale | None = None):
        self.r_est, self.scale, self.gyro = r_est, scale, gyro
        self.heading = heading if heading is not None else HeadingScale()
        self._n = r_est.state_size
        self._ng = gyro.state_size if gyro is not None else 0
        self._ns = scale.state_size

    @property
    def r(self):
        return self.r_est.r

    def get_state(self) -> np.ndarray:
        parts = [self.r_est.get_state()] + ([self.gyro.get_state()] if self.gyro is not None else [])
        return np.concatenate(parts + [self.scale.get_state(), self.heading.get_state()])

    def set_state(self, v) -> None:
        v = np.asarray(v, dtype=float)
        n, ng, ns = self._n, self._ng, self._ns
        self.r_est.set_state(v[:n])
        if self.gyro is not None:
            self.gyro.set_state(v[n:n + ng])
        self.scale.set_state(v[n + ng:n + ng + ns])
        self.heading.set_state(v[n + ng + ns:])

    def local_snapshot(self) -> np.ndarray:
        """The estimators a local step feeds (R_v and the gyro noise; not the fixes' scale)."""
        parts = [self.r_est.get_state()] + ([self.gyro.get_state()] if self.gyro is not None else [])
        return np.concatenate(parts)

    def local_restore(self, v) -> None:
        v = np.asarray(v, dtype=float)
        self.r_est.set_state(v[:self._n])
        if self.gyro is not None:
            self.gyro.set_state(v[self._n:self._n + self._ng])


def psd_part(D) -> np.ndarray:
    """The positive semi-definite part of the symmetric part of ``D`` (negative eigenvalues dropped):
    the growth of a step, without the rotation of the existing covariance that ``A_p P A_p^T`` adds."""
    D = 0.5 * (np.asarray(D, dtype=float) + np.asarray(D, dtype=float).T)
    w, V = np.linalg.eigh(D)
    return (V * np.maximum(w, 0.0)) @ V.T


def _innermost(kernel):
    k = kernel
    while "_k" in getattr(k, "__dict__", {}):
        k = k.__dict__["_k"]
    return k


def _forwarded(name: str) -> property:
    """A property read from and written to the wrapped kernel ``self._k``."""
    return property(lambda self: getattr(self._k, name), lambda self, value: setattr(self._k, name, value))


class AdaptiveNoiseKernel:
    """A linear-local cascade kernel (KF2s4m, KF2e4m; possibly inside a
    :class:`~evloc_drake.estimation.global_fusion.MotionNoiseKernel`) with adaptive noise
    (``filter.adaptive_noise: true``): before each local step the redundant yaw-rate channels update
    :class:`RedundantChannelsR` and the innermost kernel's R_v is replaced; after it the pose
    covariance growth is scaled by :class:`InnovationScale`'s ``alpha``, which each global fix
    updates through :meth:`note_global_innovation`. ``adapter`` holds the state the caller saves and
    restores; :meth:`adaptive_snapshot`/:meth:`adaptive_restore` let a history replay re-run steps without counting
    their measurements twice.
    """

    def __init__(self, kernel, window: int = 400, fix_window: int = 15, floor: float = 0.01, ceil: float = 1e3):
        from .global_fusion import set_measurement_noise
        inner = _innermost(kernel)
        if not getattr(getattr(inner, "model", None), "linear_local", False) or not hasattr(inner, "B_v"):
            raise ValueError("adaptive_noise needs a linear-local cascade kernel (KF2s4m, KF2e4m)")
        self._k = kernel
        self._inner = inner
        self._set_R = set_measurement_noise
        H = np.asarray(inner.H_v, dtype=float)
        # the gyro's white noise for a MotionNoiseKernel's odometry error model (z_v = [v, w_enc, w_gyr, w_comp])
        em = getattr(kernel, "error_model", None)
        gyro = None
        if (em is not None and hasattr(kernel, "set_yaw_noise") and em.gyro_weight > 0.0 and em.gyro_noise_sigma > 0.0
                and H.shape[0] == 4):
            from evloc_drake.models.sensors import step_means_rounding_variance
            gyro = GyroWhiteNoise(em.gyro_noise_sigma)
            self._wheel_var = step_means_rounding_variance(GyroWhiteNoise.rounding_weights(),
                                                           float(inner.model.params.wheel_radius), float(inner.Ts))
        self.adapter = _AdaptiveState(
            RedundantChannelsR(np.diag(inner.R_v), redundant_groups(H), window=window, floor=floor, ceil=ceil),
            InnovationScale(window=fix_window), gyro)
        self._ip = list(inner.pose_index)
        self._r_applied = np.diag(np.asarray(inner.R_v, dtype=float)).copy()
        self._g_applied = gyro.var if gyro is not None else None

    def __getattr__(self, name):
        return getattr(self._k, name)

    # the MotionNoiseKernel's consider state and second-order lever, when it is wrapped (GlobalFusion saves
    # and restores them): read and written through (__getattr__ alone would set them on this wrapper)
    S = _forwarded("S")
    second_order_lever = _forwarded("second_order_lever")

    @property
    def wrapped(self):
        return self._k

    @property
    def alpha(self) -> float:
        return self.adapter.scale.alpha

    @property
    def gyro_noise_sigma(self):
        """The gyro white noise the odometry error model uses now (None: not estimated)."""
        g = self.adapter.gyro
        return g.sigma if g is not None else None

    def local_step(self, x, P, u, z_v):
        gyro = self.adapter.gyro
        used = False
        if z_v is not None:
            z = np.asarray(z_v, dtype=float).reshape(-1)
            if z.shape == self.adapter.r.shape and np.all(np.isfinite(z)):
                self.adapter.r_est.update(z)
                if gyro is not None:
                    pred = self._k.error_model.encoder_yaw_rate_variance(self._k.motion(z[0], z[1]), self._wheel_var)
                    gyro.update(z[1], z[2], pred)
                    used = True
        if gyro is not None and not used:
            gyro.break_pair()
        r = self.adapter.r               # also after the caller restored a saved state
        g = gyro.var if gyro is not None else None
        if not np.array_equal(r, self._r_applied) or g != self._g_applied:
            if not np.array_equal(r, self._r_applied):
                self._set_R(self._inner, r)
            self._r_applied = r.copy()
            self._g_applied = g
            yaw = getattr(self._k, "set_yaw_noise", None)     # a MotionNoiseKernel's yaw-rate shares
            if yaw is not None:
                yaw(r, math.sqrt(g) if g is not None else None)
        x2, P2 = self._k.local_step(x, P, u, z_v)
        sc = self.adapter.scale
        i = self._ip
        D = psd_part(np.asarray(P2, dtype=float)[np.ix_(i, i)] - np.asarray(P, dtype=float)[np.ix_(i, i)])
        g = 0.5 * (D[0, 0] + D[1, 1])
        sc.g_acc += g
        hs = self.adapter.heading
        hs.g_acc += D[2, 2]
        if sc.alpha > 1.0:                 # the growth, scaled; isotropic in (x, y)
            P2 = np.array(P2, dtype=float, copy=True)
            e = (sc.alpha - 1.0) * g
            P2[i[0], i[0]] += e
            P2[i[1], i[1]] += e
            P2[i[2], i[2]] += (sc.alpha - 1.0) * D[2, 2]
            sc.infl_acc += e
            hs.infl_acc += (sc.alpha - 1.0) * D[2, 2]
        return x2, P2

    def note_global_innovation(self, z, pose, P_p, R_p, extra=None) -> np.ndarray:
        """A global fix at the instant it is fused: ``z`` and ``pose`` (x, y, ...), the pose prior and
        the fix's white covariance as the sensor gives it (pose blocks). ``extra``: the rest of the
        predicted innovation covariance that is not the fix's white noise (the GPS bias consider terms
        ``C H_b^T + H_b C^T + var H_b H_b^T``, :class:`~evloc_drake.estimation.global_fusion.CorrelatedFixError`),
        or None. Covariance matching estimates the white measurement noise from the innovations, R = C_nu -
        H P^- H^T (Mehra 1972; Mohamed & Schwarz 1999's innovation-based estimator), so with a correlated
        error the model is ``E[nu nu^T] = P + extra + beta R``: ``extra`` counts with the prior, unscaled.
        Returns ``beta R_p`` with the heading variance scaled by :class:`HeadingScale`'s ``beta_th`` instead (the
        scales updated by this fix's innovation); the caller adds ``extra``."""
        sc = self.adapter.scale
        self.adapter.heading.pending = 0.0     # a fix without a heading: no later correction is the last one's
        R_p = np.asarray(R_p, dtype=float)
        nu = np.asarray(z, dtype=float)[:2] - np.asarray(pose, dtype=float)[:2]
        P0 = np.array(P_p, dtype=float)[:2, :2] - sc.infl_acc * np.eye(2)
        if extra is not None:
            P0 = P0 + np.asarray(extra, dtype=float)[:2, :2]
        sc.observe(nu, P0, sc.g_acc, R_p)
        sc.g_acc = sc.infl_acc = 0.0
        out = sc.beta * R_p
        hs = self.adapter.heading
        if R_p.shape[0] >= 3 and 0.0 < R_p[2, 2] < NO_HEADING_VAR and len(z) >= 3 and len(pose) >= 3:
            p0 = float(np.asarray(P_p, dtype=float)[2, 2]) - hs.infl_acc
            if extra is not None and np.asarray(extra).shape[0] >= 3:
                p0 += float(np.asarray(extra, dtype=float)[2, 2])
            hs.observe(float(z[2]) - float(pose[2]), p0, hs.g_acc, float(R_p[2, 2]), sc.alpha)
            # the heading row and column scaled by beta_th instead of beta (a diagonal R: its variance only)
            f = math.sqrt(hs.beta / sc.beta)
            out = np.array(out, dtype=float, copy=True)
            out[2, :] *= f
            out[:, 2] *= f
        hs.g_acc = hs.infl_acc = 0.0
        return out

    def note_global_correction(self, prior_pose, posterior_pose, reset: bool = False) -> None:
        """The pose before and after the filter fused the fix last given to :meth:`note_global_innovation`
        (not called for a fix the gate refused; ``reset``: the fix replaced the pose): :class:`HeadingScale`
        replays the heading correction."""
        self.adapter.heading.note_correction(float(posterior_pose[2]) - float(prior_pose[2]), reset)

    def adaptive_snapshot(self):
        return self.adapter.local_snapshot()

    def adaptive_restore(self, state) -> None:
        self.adapter.local_restore(state)
