"""The event-based filters as dependency-free C99 for a microcontroller (``evloc export-c``).

``export_c("KF2s4m", "out/c")`` writes ``kf2s4m.h`` and ``kf2s4m.c``: the local step (prediction +
z_v correction), the R_A event check (6.6)/(6.7) and the global correction of the variant's numpy
kernel, with its Q/R (``qr_tables``) baked in, in float64 or (``float32=True``) float32.

**One source.** The C is not written by hand: :mod:`.symbolic` calls the numpy kernel's own model
functions (``models/differential.py``, which take a ``math`` namespace: ``math`` at run time, ``sympy``
here) and its own Kalman corrections (``estimation/kalman.py``'s ``kf_update`` and ``pose_only_update``,
which take a ``solve``: ``np.linalg.solve`` at run time, a symbolic LU here) with sympy symbols for x,
P, u, z_v, z_p. The resulting expressions for x⁺ and P⁺ are reduced by common-subexpression
elimination and printed by :mod:`.cgen`. So the equations exist once, in ``models/`` and
``estimation/``; a change there changes the C at the next export. We chose tracing over a separate
symbolic model (or Drake's symbolic) because the numpy functions stay the definition the simulator
runs, and the trace needs only the namespace/solve arguments, not a second formulation. The stage order
of each algorithm (predict, correct, pose by (3.11), P_p by (5.42)) is composed in
:mod:`.symbolic` after the kernel class; ``tests/test_codegen.py`` pins the compiled C to the numpy
kernel on 10^4 recorded diagram steps (float64: 1e-12 relative, float32: 1e-4, identical events).

Covered: CascadeModelsKF (KF2s4m, KF2e4m), CascadeReducedEKF (EKF5s4m), CascadeEKF / InputAssignedEKF
read sequentially (CEKF5s4m, EKF5s7m). Needs sympy (``pip install evloc-drake[codegen]``) at export
time only; the C needs nothing.
"""
from __future__ import annotations


__all__ = ["SUPPORTED", "export_c", "generate_c", "kernel_for"]

#: variants the C export covers (the kernel classes of :func:`.symbolic.kernel_kind`)
SUPPORTED = ("KF2s4m", "KF2e4m", "EKF5s4m", "CEKF5s4m", "EKF5s7m")


def kernel_for(name: str, params=None):
    """The numpy kernel of a variant with its default robot parameters (as ``evloc export-c`` uses)."""
    from evloc_drake.estimation.variants import VARIANTS, make_filter
    from evloc_drake.models import params as P
    if name not in SUPPORTED:
        known = name in VARIANTS
        raise ValueError(f"{'no C export for' if known else 'unknown filter variant'} {name!r}; "
                         f"export-c covers: {', '.join(SUPPORTED)}")
    if params is None:
        params = P.ACKERMANN_NXT if VARIANTS[name].robots == ("ackermann",) else P.DIFFERENTIAL_NXT
    return make_filter(name, params)


def generate_c(kernel, name: str, float32: bool = False):
    """:class:`.cgen.GeneratedC` for a kernel instance (raises ImportError without sympy)."""
    from .cgen import generate_c as _gen
    return _gen(kernel, name, float32)


def export_c(name: str, out_dir, float32: bool = False, kernel=None):
    """Write ``<name>.h`` and ``<name>.c`` into ``out_dir``; returns the :class:`.cgen.GeneratedC`."""
    gen = generate_c(kernel if kernel is not None else kernel_for(name), name, float32)
    gen.write(out_dir)
    return gen
