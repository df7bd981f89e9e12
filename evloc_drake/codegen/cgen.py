"""Print the symbolic trace (:mod:`evloc_drake.codegen.symbolic`) as one C99 header and source.

The C uses only ``sqrt``, ``sin``, ``cos`` and ``atan2`` from libm (``sqrtf`` ... with ``--float32``;
integer powers are printed as products, never ``pow``), no malloc, no globals beyond ``static const``
tables, and a fixed-size state struct ``{x[n], P[packed]}``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Dict, List, Tuple

import numpy as np
import sympy as sp
from sympy.codegen.ast import float32 as _f32, float64 as _f64, real as _real
from sympy.printing.c import C99CodePrinter
from sympy.printing.precedence import PRECEDENCE

from .symbolic import kernel_kind, state_layout, trace_kernel

__all__ = ["GeneratedC", "generate_c", "LIBM_FUNCTIONS"]

#: the only libm functions the generated C may call (float64 names; float32 adds an ``f``)
LIBM_FUNCTIONS = ("sqrt", "sin", "cos", "atan2")


class _Printer(C99CodePrinter):
    """C99 printer without ``pow``: integer powers as products, 1/2 powers as sqrt."""

    def __init__(self, single: bool):
        super().__init__({"type_aliases": {_real: _f32 if single else _f64}})
        self.single = single

    def _fn(self, name):
        return name + ("f" if self.single else "")

    def _print_Pow(self, expr):
        b, e = expr.base, expr.exp
        one = self._print(sp.Float(1.0))
        if e.is_Integer and e != 0 and abs(int(e)) <= 8:
            k = abs(int(e))
            base = self.parenthesize(b, PRECEDENCE["Mul"] + 1)
            prod = "*".join([base] * k)
            prod = f"({prod})" if k > 1 else prod
            return prod if e > 0 else f"({one}/{prod})"
        if e == sp.Rational(1, 2):
            return f"{self._fn('sqrt')}({self._print(b)})"
        if e == -sp.Rational(1, 2):
            return f"({one}/{self._fn('sqrt')}({self._print(b)}))"
        raise ValueError(f"the exported C calls no pow(): cannot print {expr}")

    def _print_Piecewise(self, expr):
        if len(expr.args) != 2 or expr.args[1].cond != True:   # noqa: E712 (sympy true)
            raise ValueError(f"only two-branch Piecewise is printed: {expr}")
        (a, c), (b, _) = expr.args
        return f"(({self._print(c)}) ? ({self._print(a)}) : ({self._print(b)}))"


@dataclass
class GeneratedC:
    """The generated files and what a caller needs to drive them."""

    name: str                       # variant name, e.g. KF2s4m
    prefix: str                     # C identifier prefix, e.g. evloc_kf2s4m
    single: bool                    # float32
    n: int
    u_dim: int
    zv_dim: int
    layout: List[Tuple[int, int]]   # packed P: entry k holds P[i, j] = P[j, i]
    files: Dict[str, str]           # file name -> text
    ops: Dict[str, Dict[str, int]] = field(default_factory=dict)   # per function: flops and libm calls

    @property
    def state_reals(self) -> int:
        return self.n + len(self.layout)

    def write(self, out_dir):
        from pathlib import Path
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        for fname, text in self.files.items():
            p = out / fname
            p.write_text(text)
            paths.append(p)
        return paths


def _count(exprs) -> Dict[str, int]:
    """Floating-point operations (add, sub, mul, div, neg, compare; integer powers as products) and libm
    calls in the given expressions (after CSE: what the C executes)."""
    flops = calls = 0
    for e in exprs:
        for sub in sp.preorder_traversal(e):
            if isinstance(sub, (sp.Add, sp.Mul)):
                flops += len(sub.args) - 1
            elif isinstance(sub, sp.Pow):
                if sub.exp.is_Integer:
                    flops += abs(int(sub.exp)) - 1 + (1 if sub.exp < 0 else 0)
                else:
                    calls += 1
            elif isinstance(sub, (sp.sin, sp.cos, sp.atan2)):
                calls += 1
            elif isinstance(sub, sp.core.relational.Relational):
                flops += 1
    return {"flops": flops, "libm": calls}


def _tidy(e):
    """``1.0*a`` (from symmetrising ``0.5*(a + a)``) printed as ``a``: the same number, less to read."""
    return sp.sympify(e).xreplace({sp.Float(1.0): sp.Integer(1), sp.Float(-1.0): sp.Integer(-1)})


def _block(trace, pr: _Printer, real: str, indent: str, counter) -> Tuple[List[str], Dict[str, int]]:
    """C statements of one trace: loads of the inputs it uses, CSE'd temporaries, stores."""
    assigns: List[Tuple[sp.Symbol, sp.Expr]] = []
    for stage in trace.stages:
        syms, exprs = zip(*stage)
        repl, red = sp.cse([_tidy(e) for e in exprs], symbols=counter)
        assigns += list(repl) + list(zip(syms, red))
    # an output equal to the input it is stored over (the velocity after a pose-only correction) is not stored
    outputs = [(t, _tidy(e)) for t, e in trace.outputs
               if not (e.is_Symbol and trace.inputs.get(e.name) == t)]
    repl, outs = sp.cse([e for _, e in outputs], symbols=counter)
    assigns += list(repl)
    # keep what the outputs need (unused temporaries would warn under -Wall -Werror)
    need = set()
    for e in outs:
        need |= e.free_symbols
    kept = []
    for s, e in reversed(assigns):
        if s in need:
            kept.append((s, e))
            need |= e.free_symbols
    kept.reverse()
    lines = [f"{indent}const {real} {name} = {lv};" for name, lv in trace.inputs.items() if sp.Symbol(name) in need]
    lines += [f"{indent}const {real} {s} = {pr.doprint(e)};" for s, e in kept]
    for (target, _), e in zip(outputs, outs):
        lines.append(f"{indent}return {pr.doprint(e)};" if target == "ra" else f"{indent}{target} = {pr.doprint(e)};")
    return lines, _count([e for _, e in kept] + list(outs))


def _array(pr, values):
    return "{" + ", ".join(pr.doprint(sp.Float(float(v), 17)) for v in values) + "}"


def generate_c(kernel, name: str, float32: bool = False) -> GeneratedC:
    """Header and source for ``kernel`` (a CascadeModelsKF, CascadeReducedEKF or CascadeEKF on a model
    whose functions take a math namespace); ``name`` names the files and the C prefix."""
    kernel_kind(kernel)                 # raises ValueError for a kernel the export does not cover
    ident = re.sub(r"[^0-9a-zA-Z]", "_", name).lower()
    prefix = f"evloc_{ident}"
    P_ = prefix.upper()
    pr = _Printer(float32)
    real = f"{prefix}_real"
    ctype = "float" if float32 else "double"
    layout = state_layout(kernel)
    traces = trace_kernel(kernel, layout)
    n, ud, zd = kernel.n, kernel.u_dim, kernel.zv_dim
    counter = sp.numbered_symbols("c")
    ind = "        "
    corr, ops_c = _block(traces["local_correct"], pr, real, ind, counter)
    pred, ops_p = _block(traces["local_predict"], pr, real, ind, counter)
    glob, ops_g = _block(traces["global"], pr, real, "    ", counter)
    ra, ops_r = _block(traces["ra"], pr, real, "    ", counter)
    R_p = np.asarray(kernel.R_p, float)
    if np.any(R_p != np.diag(np.diag(R_p))):
        raise ValueError(f"{name}: the C export takes a diagonal R_p (got {R_p.tolist()})")
    P0 = np.asarray(kernel.P0, float)
    layout_doc = " ".join(f"[{k}]=P({i},{j})" for k, (i, j) in enumerate(layout))
    precision = "float32" if float32 else "float64"
    fin = f"{prefix}_finite"
    zero = pr.doprint(sp.Float(0.0))
    half = pr.doprint(sp.Float(0.5))
    model = kernel.model.name

    header = f"""/* {name}: event-based localization filter ({type(kernel).__name__}, model {model}), {precision}.
 * Generated by evloc_drake.codegen (`evloc export-c {name}`) from the numpy kernel's equations.
 * Do not edit: regenerate. Dependency-free C99: libm sqrt/sin/cos/atan2 only, no malloc.
 *
 * Per step (every Ts = {kernel.Ts:g} s):
 *   flags = {prefix}_local_step(&s, u, z_v);                 prediction + z_v correction
 *   if ({prefix}_event(&s, robot_area, ra_lim)) ask for z_p;   R_A > R_A,lim, eqs. (6.6)/(6.7)
 *   when a reply z_p arrives: {prefix}_global_correct(&s, z_p, R_p_diag or NULL);
 * The delay compensation (8.1) of z_p is the caller's (x += v_x dT, y += v_y dT).
 */
#ifndef {P_}_H
#define {P_}_H

#include <stddef.h>

typedef {ctype} {real};

#define {P_}_N {n}                 /* states: x, y, theta, then the velocities */
#define {P_}_U_DIM {ud}             /* input u (accelerations) */
#define {P_}_ZV_DIM {zd}            /* local measurement z_v */
#define {P_}_P_PACKED {len(layout)}         /* stored entries of the symmetric covariance */
#define {P_}_INPUT_REJECTED 1      /* local_step flag: u not finite, used u = 0 */
#define {P_}_ZV_REJECTED 2         /* local_step flag: z_v missing or not finite, predicted only */

/* Packed P (upper triangle, entries the filter can make non-zero): {layout_doc} */
typedef struct {{
    {real} x[{n}];
    {real} P[{len(layout)}];
}} {prefix}_state;

/* x0 (NULL: zeros) and a full row-major P0[{n * n}] (NULL: the variant's P0), symmetrised. */
void {prefix}_init({prefix}_state *s, const {real} x0[{n}], const {real} P0[{n * n}]);
/* Prediction and local correction; returns the REJECTED flags. z_v may be NULL (predict only). */
int {prefix}_local_step({prefix}_state *s, const {real} u[{ud}], const {real} z_v[{zd}]);
/* Normalised 3-sigma ellipse area R_A = pi a b / A_robot of the (x, y) covariance, eq. (6.7). */
{real} {prefix}_ra(const {prefix}_state *s, {real} robot_area);
/* 1 when R_A > R_A,lim: ask for a global correction. */
int {prefix}_event(const {prefix}_state *s, {real} robot_area, {real} ra_lim);
/* Global correction with z_p = [x, y, theta] and its covariance diagonal (NULL: the variant's R_p).
 * Returns 0 when applied, 1 when z_p or R_p is not finite (state unchanged). */
int {prefix}_global_correct({prefix}_state *s, const {real} z_p[3], const {real} R_p_diag[3]);
/* The full row-major covariance P[{n * n}]. */
void {prefix}_covariance(const {prefix}_state *s, {real} P[{n * n}]);

#endif
"""
    idx = np.full((n, n), -1, dtype=int)
    for k, (i, j) in enumerate(layout):
        idx[i, j] = idx[j, i] = k
    pack_idx = "{" + ", ".join(str(v) for v in idx.reshape(-1)) + "}"
    u_copy = " ".join(f"u[{i}] = u_in[{i}];" for i in range(ud))
    u_zero = " ".join(f"u[{i}] = {zero};" for i in range(ud))
    u_sum = " + ".join(f"u_in[{i}]" for i in range(ud))
    z_sum = " + ".join(f"z[{i}]" for i in range(zd))
    nl = "\n"
    source = f"""/* {name} ({precision}): generated by evloc_drake.codegen, do not edit. See {ident}.h. */
#include <math.h>
#include "{ident}.h"

typedef {real} real_t;

/* entry of the packed P holding P[i][j] (row-major n x n), -1: identically zero */
static const int {prefix}_pack[{n * n}] = {pack_idx};
static const real_t {prefix}_P0[{n * n}] = {_array(pr, P0.reshape(-1))};
static const real_t {prefix}_R_p[3] = {_array(pr, np.diag(R_p))};

/* finite iff v - v == 0 (NaN and +-inf give NaN); no libm, no isfinite macro needed */
static int {fin}(real_t v)
{{
    return (v - v) == (v - v);
}}

void {prefix}_init({prefix}_state *s, const real_t x0[{n}], const real_t P0[{n * n}])
{{
    int i, j;
    const real_t *Q = P0 ? P0 : {prefix}_P0;
    for (i = 0; i < {n}; ++i) s->x[i] = x0 ? x0[i] : {zero};
    for (i = 0; i < {n}; ++i)
        for (j = i; j < {n}; ++j)
            if ({prefix}_pack[i * {n} + j] >= 0)
                s->P[{prefix}_pack[i * {n} + j]] = {half} * (Q[i * {n} + j] + Q[j * {n} + i]);
}}

void {prefix}_covariance(const {prefix}_state *s, real_t P[{n * n}])
{{
    int k;
    for (k = 0; k < {n * n}; ++k) P[k] = {prefix}_pack[k] >= 0 ? s->P[{prefix}_pack[k]] : {zero};
}}

int {prefix}_local_step({prefix}_state *s, const real_t u_in[{ud}], const real_t z[{zd}])
{{
    int flags = 0;
    real_t u[{ud}];
    if (u_in && {fin}({u_sum})) {{
        {u_copy}
    }} else {{
        {u_zero}
        flags |= {P_}_INPUT_REJECTED;
    }}
    if (z && {fin}({z_sum})) {{
{nl.join(corr)}
    }} else {{
{nl.join(pred)}
        flags |= {P_}_ZV_REJECTED;
    }}
    return flags;
}}

real_t {prefix}_ra(const {prefix}_state *s, real_t robot_area)
{{
{nl.join(ra)}
}}

int {prefix}_event(const {prefix}_state *s, real_t robot_area, real_t ra_lim)
{{
    return {prefix}_ra(s, robot_area) > ra_lim;
}}

int {prefix}_global_correct({prefix}_state *s, const real_t z[3], const real_t R_p_diag[3])
{{
    const real_t *r = R_p_diag ? R_p_diag : {prefix}_R_p;
    if (!{fin}(z[0] + z[1] + z[2]) || !{fin}(r[0] + r[1] + r[2])) return 1;
    {{
{nl.join("    " + l for l in glob)}
    }}
    return 0;
}}
"""
    ops = {"local_correct": ops_c, "local_predict": ops_p, "global": ops_g, "ra": ops_r}
    return GeneratedC(name, prefix, bool(float32), n, ud, zd, layout,
                      {f"{ident}.h": header, f"{ident}.c": source}, ops)
