"""The protocol every fusion kernel implements (numpy only)."""
from __future__ import annotations

from typing import Protocol, Tuple, runtime_checkable


@runtime_checkable
class FilterKernel(Protocol):
    """Everything :class:`~evloc_drake.systems.filters.LocalizationFilter`, the simulated world and the
    bridge call on a kernel; a class with these members can be registered as a variant
    (``variants.register_variant``). Stateless: ``(x, P)`` live in the caller."""

    n: int                                  # length of x
    u_dim: int                              # length of the input u (0: no ``u`` port)
    zv_dim: int                             # length of the local measurement z_v
    pose_index: Tuple[int, int, int]        # indices of x, y, theta in x
    uses_encoders_only: bool                # z_v is the raw wheel-encoder vector z_enc

    def initial_state(self, x0=None, P0=None):
        """``(x, P)`` to start from."""

    def local_step(self, x, P, u, z_v):
        """Prediction + local correction, every Ts -> ``(x, P)``; invalid z_v: prediction only."""

    def global_correct(self, x, P, z_p, R_p=None):
        """Global correction with z_p = [x, y, theta] -> ``(x, P)``; invalid z_p: no-op."""

    def global_correct_simplified(self, x, P, z_p_shifted, P0_p=None):
        """The simplified correction (8.2): pose replaced, P_p reset to ``P0_p`` -> ``(x, P)``."""

    def pose_covariance(self, P):
        """3x3 covariance of (x, y, theta)."""

    def velocity_global(self, x):
        """World-frame velocity ``(vx_W, vy_W)`` for the delay compensation (8.1)."""
