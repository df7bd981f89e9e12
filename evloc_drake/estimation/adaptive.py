"""Innovation-based adaptation of the local sensors' measurement noise R (off by default).

Sage-Husa estimator (A. P. Sage and G. W. Husa, "Adaptive filtering with unknown prior statistics",
JACC 1969), the recursive, fading-memory form of innovation covariance matching (Mehra 1972): with
the innovation ``nu_k = z_k - H x_k^-`` and the prior measurement covariance ``H P_k^- H^T``,

    R_k = (1 - d_k) R_{k-1} + d_k (nu_k nu_k^T - H P_k^- H^T),   d_k = (1 - b) / (1 - b^(k+1)),

with forgetting factor ``b`` (effective memory ``1/(1-b)`` steps; k counts from 1, so R0 weighs as
one sample). Only the diagonal is adapted
(the channels are independent sensors), and each entry is kept in ``[floor, ceil]`` times its
configured value, because the raw estimate can go negative (a known weakness of Sage-Husa). A
non-finite innovation is skipped and counted.

For robots whose sensors differ from the configured noise (a noisier gyro than Table 8.1 assumes).
The thesis lists adaptive Q/R tuning as future work (§12.2, item 2).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["SageHusaR"]


class SageHusaR:
    """Diagonal Sage-Husa adaptation of R.

    ``R0``: configured R (vector of variances or a diagonal matrix); ``forgetting`` b in (0, 1);
    ``floor``/``ceil``: bounds relative to R0. ``update(nu, HPHt)`` returns the adapted diagonal.
    """

    def __init__(self, R0, forgetting: float = 0.995, floor: float = 0.05, ceil: float = 1e4):
        r = np.asarray(R0, dtype=float)
        r = np.diag(r) if r.ndim == 2 else r.reshape(-1)
        if not (np.all(np.isfinite(r)) and np.all(r > 0)):
            raise ValueError("R0 must be positive and finite")
        if not (0.0 < forgetting < 1.0):
            raise ValueError("forgetting must be in (0, 1)")
        if not (0.0 < floor <= 1.0 <= ceil):
            raise ValueError("need 0 < floor <= 1 <= ceil")
        self.R0 = r.copy()
        self.r = r.copy()
        self.b = float(forgetting)
        self._lo = floor * r
        self._hi = ceil * r
        self._bk = 1.0            # b^k
        self.steps = 0
        self.skipped = 0

    def update(self, nu, HPHt) -> np.ndarray:
        """One step with innovation ``nu`` (m) and ``H P^- H^T`` (m x m, or its diagonal)."""
        nu = np.asarray(nu, dtype=float).reshape(-1)
        h = np.asarray(HPHt, dtype=float)
        h = np.diag(h) if h.ndim == 2 else h.reshape(-1)
        if nu.shape != self.r.shape or h.shape != self.r.shape or not math.isfinite(float(nu @ nu + h.sum())):
            self.skipped += 1
            return self.r
        self._bk *= self.b
        d = (1.0 - self.b) / (1.0 - self._bk * self.b)
        self.r = np.clip((1.0 - d) * self.r + d * (nu * nu - h), self._lo, self._hi)
        self.steps += 1
        return self.r

    @property
    def state_size(self) -> int:
        return self.r.shape[0] + 2

    def get_state(self) -> np.ndarray:
        return np.concatenate([self.r, [self._bk, self.steps]])

    def set_state(self, v) -> None:
        v = np.asarray(v, dtype=float)
        m = self.r.shape[0]
        self.r = v[:m].copy()
        self._bk, self.steps = float(v[m]), int(v[m + 1])

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r)
