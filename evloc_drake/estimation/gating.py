"""Innovation (Mahalanobis, chi-square) gate on global and cooperative corrections, with kidnap
recovery.

A correction with innovation ``nu = z - H x`` and innovation covariance ``S = H P H^T + R`` is
accepted when ``d2 = nu^T S^-1 nu <= chi2_{dof}(p)`` (robot_localization's
``*_rejection_threshold``, PX4 EKF2's innovation gates; the thesis fuses every fix). ``dof`` is the
number of gated components (default x, y).

Kidnap recovery: a robot that really was moved has every later fix gated. The gate keeps the run
of consecutive gated fixes; their innovations ``nu_i`` (fix minus estimate) agree with each other
when the robot moved and the estimate only carried the old error along: the pairwise test
``(nu_i - nu_j)^T (R_i + R_j)^-1 (nu_i - nu_j) <= chi2_dof(p)`` holds against the run's first fix
(plus, optionally, the estimate's own covariance growth between them). After ``recover_after``
agreeing gated fixes in a row the verdict is ``REINIT``: the caller re-initialises the pose from
the fix (and its covariance from R), the event is counted and a warning issued. A gated fix that
disagrees with the run restarts the run from it (outliers do not add up to a recovery).
"""
from __future__ import annotations

import math
import warnings
from typing import Optional, Sequence

import numpy as np

__all__ = ["chi2_quantile", "mahalanobis2", "InnovationGate", "ACCEPT", "REJECT", "REINIT",
           "KidnapWarning"]

ACCEPT, REJECT, REINIT = "accept", "reject", "reinit"


class KidnapWarning(UserWarning):
    """The gate re-initialised the pose from the global sensor (kidnap recovery)."""


def chi2_quantile(dof: int, prob: float) -> float:
    """Quantile of the chi-square distribution with ``dof`` degrees of freedom."""
    dof = int(dof)
    if dof < 1 or not (0.0 < prob < 1.0):
        raise ValueError("dof must be >= 1 and prob in (0, 1)")
    if dof == 2:
        return -2.0 * math.log1p(-prob)          # closed form
    from scipy.stats import chi2                  # once, at construction
    return float(chi2.ppf(prob, dof))


def mahalanobis2(nu, S) -> float:
    """``nu^T S^-1 nu`` (via solve); inf for a singular or non-finite S."""
    nu = np.asarray(nu, dtype=float)
    try:
        d2 = float(nu @ np.linalg.solve(S, nu))
    except np.linalg.LinAlgError:
        return math.inf
    return d2 if math.isfinite(d2) and d2 >= 0.0 else math.inf


def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class InnovationGate:
    """Chi-square innovation gate on pose fixes ``z = [x, y, theta]`` with kidnap recovery.

    ``components``: indices of the pose that are gated (default (0, 1): position; theta, index 2,
    is wrapped). ``prob`` (default 0.997) or ``threshold`` (a d2 value) sets the gate.
    ``recover_after`` (K): gated fixes in a row that agree with each other before ``REINIT``
    (0 disables recovery). ``agree_prob``: the pairwise agreement test's probability.

    Counters: ``accepted``, ``rejected``, ``reinit``; ``last_d2``.
    """

    def __init__(self, components: Sequence[int] = (0, 1), prob: float = 0.997,
                 threshold: Optional[float] = None, recover_after: int = 3, agree_prob: float = 0.997,
                 warn: bool = True):
        self.components = tuple(int(i) for i in components)
        if not self.components or any(i not in (0, 1, 2) for i in self.components):
            raise ValueError("components must be a non-empty subset of (0, 1, 2)")
        dof = len(self.components)
        if threshold is not None:
            threshold = float(threshold)
            if not (threshold > 0.0 and math.isfinite(threshold)):
                raise ValueError("threshold must be a positive number")
            self.threshold = threshold
        else:
            self.threshold = chi2_quantile(dof, prob)
        self.agree_threshold = chi2_quantile(dof, agree_prob)
        self.recover_after = int(recover_after)
        if self.recover_after < 0:
            raise ValueError("recover_after must be >= 0")
        self.warn = bool(warn)
        self._idx = np.array(self.components)
        self._run = []              # [(nu, R)] of the current run of gated fixes
        self.accepted = 0
        self.rejected = 0
        self.reinit = 0
        self.last_d2 = math.nan

    def innovation(self, z, pose) -> np.ndarray:
        """Gated components of ``z - pose`` (theta wrapped)."""
        nu = np.asarray(z, dtype=float)[:3] - np.asarray(pose, dtype=float)[:3]
        nu[2] = _wrap(nu[2])
        return nu[self._idx]

    def check(self, z, pose, P_p, R_p, t: Optional[float] = None) -> str:
        """Verdict for one fix: ``ACCEPT``, ``REJECT`` or ``REINIT``.

        ``pose`` (3) and ``P_p`` (3x3) are the estimate and its covariance at the fix's instant;
        ``R_p`` (3x3) the fix's covariance. A non-finite input is ``REJECT``."""
        ix = self._idx
        nu = self.innovation(z, pose)
        P = np.asarray(P_p, dtype=float)[np.ix_(ix, ix)]
        R = np.asarray(R_p, dtype=float)[np.ix_(ix, ix)]
        d2 = mahalanobis2(nu, P + R)
        self.last_d2 = d2
        if d2 <= self.threshold:
            self._run.clear()
            self.accepted += 1
            return ACCEPT
        self.rejected += 1
        if self.recover_after == 0 or not math.isfinite(d2):
            return REJECT
        if self._run:
            nu0, R0 = self._run[0]
            if mahalanobis2(nu - nu0, R + R0) > self.agree_threshold:
                self._run.clear()               # disagrees: an outlier, or a new displacement
        self._run.append((nu, R))
        if len(self._run) >= self.recover_after:
            self._run.clear()
            self.reinit += 1
            if self.warn:
                when = "" if t is None else f" at t = {t:.2f} s"
                warnings.warn(f"innovation gate: {self.recover_after} consistent fixes in a row were "
                              f"{math.sqrt(d2):.1f} sigma from the estimate{when}; re-initialising the "
                              "pose from the global sensor (kidnap recovery)", KidnapWarning, stacklevel=2)
            return REINIT
        return REJECT

    @staticmethod
    def reinitialise(x, P, z, R_p, pose_index=(0, 1, 2)):
        """``(x, P)`` with the pose set to ``z`` and its covariance to ``R_p`` (cross terms zeroed)."""
        x = np.array(x, dtype=float)
        P = np.array(P, dtype=float)
        i = list(pose_index)
        x[i] = np.asarray(z, dtype=float)[:3]
        P[i, :] = 0.0
        P[:, i] = 0.0
        P[np.ix_(i, i)] = np.asarray(R_p, dtype=float)
        return x, P

    # the run of gated fixes as a flat vector (so a LeafSystem keeps it in its state): agreement is
    # tested against the run's first fix only, so the run is (length, nu_0, R_0)
    @property
    def state_size(self) -> int:
        d = len(self.components)
        return 1 + d + d * d

    def get_state(self) -> np.ndarray:
        d = len(self.components)
        v = np.zeros(self.state_size)
        if self._run:
            v[0] = len(self._run)
            v[1:1 + d] = self._run[0][0]
            v[1 + d:] = np.asarray(self._run[0][1]).reshape(-1)
        return v

    def set_state(self, v) -> None:
        d = len(self.components)
        v = np.asarray(v, dtype=float)
        n = int(v[0])
        self._run = [(v[1:1 + d].copy(), v[1 + d:].reshape(d, d).copy())] * n

    def counts(self) -> dict:
        return {"gate_accepted": self.accepted, "gate_rejected": self.rejected, "gate_reinit": self.reinit}
