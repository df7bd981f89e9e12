"""The generated C filters (evloc export-c) against the numpy kernels, on recorded diagram inputs.

A shipped diagram runs 10^4 steps in Drake with the kernel's ``local_step`` / ``global_correct`` wrapped
to record what the filter system passes them (u, z_v, the delay-compensated z_p and its R_p). The
same inputs then drive the numpy kernel and the compiled C (ctypes); every step compares x, P, R_A and
the event flag R_A > R_A,lim, and the rejection flags on a few injected NaN inputs.
"""
from __future__ import annotations

import functools
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

sp = pytest.importorskip("sympy", reason="the C export needs sympy (pip install 'evloc-drake[codegen]')")

from evloc_drake.codegen import SUPPORTED, export_c, kernel_for  # noqa: E402
from evloc_drake.codegen.cgen import LIBM_FUNCTIONS  # noqa: E402
from evloc_drake.codegen.harness import CFilter, compile_c, find_cc  # noqa: E402
from evloc_drake.estimation import events  # noqa: E402
from evloc_drake.estimation.kalman import valid_measurement  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
STEPS = 10_000
CC = find_cc()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or clang) on PATH: "
                                                 "the generated C is not compiled or checked")

# variant -> (diagram, overrides): the Kalman global correction (the one the C exports) on the shipped paths
CASES = {
    "KF2s4m": ("differential_square_30min.yaml", ["filter.correction=kalman"]),
    "EKF5s4m": ("differential_square_30min.yaml", ["filter.name=EKF5s4m", "filter.correction=kalman"]),
    "KF2e4m": ("ackermann_double_square_30min.yaml", []),
}
# float64 / float32 bounds on max_k ||C - numpy||_inf / ||numpy||_inf (issue 13)
TOL = {False: 1e-12, True: 1e-4}


@functools.lru_cache(maxsize=None)
def recording(name):
    """One Drake run of the diagram: initial (x, P), per-step (u, z_v) and the global replies."""
    from pydrake.systems.analysis import Simulator
    from evloc_drake.scenarios.builder import build_simulation, robot_params
    from evloc_drake.scenarios.config import apply_overrides, load_experiment
    diagram, sets = CASES[name]
    sc = load_experiment(ROOT / "diagrams" / diagram).scenario
    sc = apply_overrides(sc, [f"duration={STEPS * sc.Ts}"] + sets)
    h = build_simulation(sc)
    k = h.filter.kernel
    assert k.variant == name
    rec = dict(x0=None, P0=None, u=[], z=[], glob={}, diagram_x=[], diagram_P=[])
    local, glob = k.local_step, k.global_correct

    def local_step(x, P, u, z_v):
        if rec["x0"] is None:
            rec["x0"], rec["P0"] = np.array(x, float), np.array(P, float)
        rec["u"].append(np.array(u, float))
        rec["z"].append(np.array(z_v, float))
        x, P = local(x, P, u, z_v)
        rec["diagram_x"].append(x)
        rec["diagram_P"].append(P)
        return x, P

    def global_correct(x, P, z_p, R_p=None):
        R = np.asarray(R_p, float)
        assert np.array_equal(R, np.diag(np.diag(R)))       # the C takes a diagonal R_p
        rec["glob"][len(rec["u"]) - 1] = (np.array(z_p, float), np.diag(R).copy())
        x, P = glob(x, P, z_p, R_p)
        rec["diagram_x"][-1], rec["diagram_P"][-1] = x, P
        return x, P

    k.local_step, k.global_correct = local_step, global_correct
    sim = Simulator(h.diagram)
    sim.Initialize()
    sim.AdvanceTo(sc.duration)
    rec["area"] = robot_params(sc, assumed=False).area
    rec["ra_lim"] = sc.trigger.ra_lim
    rec["kernel"] = k
    assert len(rec["u"]) >= STEPS
    for key in ("u", "z", "diagram_x", "diagram_P"):
        rec[key] = rec[key][:STEPS]
    rec["glob"] = {k: v for k, v in rec["glob"].items() if k < STEPS}
    return rec


def inputs_with_faults(rec):
    """The recorded inputs plus a few bad ones (NaN z_v, inf u, NaN z_p) to exercise the rejections."""
    u = [a.copy() for a in rec["u"]]
    z = [a.copy() for a in rec["z"]]
    glob = dict(rec["glob"])
    for k in range(997, STEPS, 1993):
        z[k][1] = np.nan
    for k in range(1499, STEPS, 2999):
        u[k][0] = np.inf
    k_bad = sorted(glob)[len(glob) // 2] + 1
    glob[k_bad] = (np.array([np.nan, 0.0, 0.0]), np.array([1e-4, 1e-4, 1e-5]))
    return u, z, glob


def run_python(kernel, rec, u, z, glob):
    x, P = kernel.initial_state(rec["x0"], rec["P0"])
    out = dict(x=[], P=[], ra=[], flags=[], glob=[])
    for k in range(STEPS):
        x, P = kernel.local_step(x, P, u[k], z[k])
        # the kernels are stateless: a rejection is what the diagram counts (systems/filters.py)
        out["flags"].append(int(not valid_measurement(u[k], kernel.u_dim))
                            | 2 * int(not valid_measurement(z[k], kernel.zv_dim)))
        if k in glob:
            x, P = kernel.global_correct(x, P, glob[k][0], np.diag(glob[k][1]))
            out["glob"].append(int(not (valid_measurement(glob[k][0], 3) and np.all(np.isfinite(glob[k][1])))))
        out["x"].append(x)
        out["P"].append(P)
        out["ra"].append(events.area_ratio(P[:2, :2], rec["area"]))
    return {k: np.array(v) for k, v in out.items()}


def run_c(cf, rec, u, z, glob):
    cf.init(rec["x0"], rec["P0"])
    out = dict(x=[], P=[], ra=[], ev=[], flags=[], glob=[])
    for k in range(STEPS):
        out["flags"].append(cf.local_step(u[k], z[k]))
        if k in glob:
            out["glob"].append(cf.global_correct(*glob[k]))
        out["x"].append(cf.x)
        out["P"].append(cf.P)
        out["ra"].append(cf.ra(rec["area"]))
        out["ev"].append(cf.event(rec["area"], rec["ra_lim"]))
    return {k: np.array(v) for k, v in out.items()}


def rel(a, b):
    """max over steps of ||a_k - b_k||_inf / ||b_k||_inf (0 where both are 0, inf where only b is)."""
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    num, den = np.max(np.abs(a - b), axis=1), np.max(np.abs(b), axis=1)
    return float(np.max(np.where(num == 0.0, 0.0, num / np.where(den == 0.0, 1e-300, den))))


def block_errors(c, py):
    """Relative errors (rel) of the pose, the velocities, R_A and each covariance block on its own, so
    a small block (P_p ~ 1e-5 beside P_v ~ 1e-2) is not hidden by a large one."""
    P, Q = c["P"], py["P"]
    err = dict(pose=rel(c["x"][:, :3], py["x"][:, :3]), vel=rel(c["x"][:, 3:], py["x"][:, 3:]),
               P_p=rel(P[:, :3, :3], Q[:, :3, :3]), P_v=rel(P[:, 3:, 3:], Q[:, 3:, 3:]),
               R_A=rel(c["ra"], py["ra"]))
    if np.any(Q[:, :3, 3:] != 0.0):
        err["P_pv"] = rel(P[:, :3, 3:], Q[:, :3, 3:])
    return err


@functools.lru_cache(maxsize=None)
def built(name, single, tmp_root):
    out = Path(tmp_root) / f"{name}_{'f32' if single else 'f64'}"
    gen = export_c(name, out, single)
    lib = compile_c([out / f"{gen.prefix[6:]}.c"], out / "lib.so")
    return gen, lib


@pytest.fixture(scope="module")
def tmp_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cexport"))


def compare(name, single, src_dir, rec):
    gen, lib = built(name, single, src_dir)
    cf = CFilter(lib, gen)
    u, z, glob = inputs_with_faults(rec)
    py = run_python(kernel_for(name), rec, u, z, glob)
    c = run_c(cf, rec, u, z, glob)
    ev_py = py["ra"] > rec["ra_lim"]
    return py, c, ev_py


def test_exported_kernel_is_the_diagrams_kernel():
    """`evloc export-c NAME` uses the variant's default kernel; it is the one the diagrams run."""
    for name in CASES:
        k, d = kernel_for(name), recording(name)["kernel"]
        for attr in ("Q", "R_v", "R_p", "P0"):
            np.testing.assert_array_equal(getattr(k, attr), getattr(d, attr), err_msg=f"{name}.{attr}")
        np.testing.assert_array_equal(k.model.G_u, d.model.G_u)
        assert k.Ts == d.Ts and getattr(k, "approx_pose_cov", None) == getattr(d, "approx_pose_cov", None)


def test_replay_reproduces_the_diagram():
    """The recorded inputs replayed through the numpy kernel give the diagram's own estimates exactly:
    the recording is complete (order, delay-compensated z_p, R_p) and corrections did happen."""
    for name in CASES:
        rec = recording(name)
        py = run_python(kernel_for(name), rec, rec["u"], rec["z"], rec["glob"])
        np.testing.assert_array_equal(py["x"], np.array(rec["diagram_x"]))
        np.testing.assert_array_equal(py["P"], np.array(rec["diagram_P"]))
        assert len(rec["glob"]) >= 5, f"{name}: only {len(rec['glob'])} global corrections in {STEPS} steps"


@needs_cc
@pytest.mark.parametrize("single", [False, True], ids=["float64", "float32"])
@pytest.mark.parametrize("name", list(CASES))
def test_c_matches_numpy_kernel_on_recorded_diagram(name, single, tmp_root):
    rec = recording(name)
    py, c, ev_py = compare(name, single, tmp_root, rec)
    err = block_errors(c, py)
    print(f"{name} {'float32' if single else 'float64'}: {STEPS} steps, {len(rec['glob'])} corrections, "
          f"{int(ev_py.sum())} event steps; max rel err " + " ".join(f"{k} {v:.1e}" for k, v in err.items()))
    assert max(err.values()) <= TOL[single], err
    if name == "EKF5s4m":
        assert "P_pv" in err                                     # the cross covariance is carried
    np.testing.assert_array_equal(c["ev"], ev_py)                # identical event steps
    assert ev_py.any() and not ev_py.all()
    np.testing.assert_array_equal(c["flags"], py["flags"])       # same rejected z_v / u steps
    assert set(py["flags"]) == {0, 1, 2}
    np.testing.assert_array_equal(c["glob"], py["glob"])         # same rejected z_p
    assert py["glob"].sum() == 1


@needs_cc
def test_an_injected_sign_flip_is_caught(tmp_root):
    """A test that cannot fail is a defect: flip one sign in a generated covariance term, recompile and
    check the float64 comparison fails by far."""
    name = "KF2s4m"
    gen, _ = built(name, False, tmp_root)
    src = Path(tmp_root) / "flip"
    gen.write(src)
    c_file = src / f"{gen.prefix[6:]}.c"
    text = c_file.read_text()
    # P(0,0) after the z_v-corrected step: P_p(0,0) + (A_pv P_v A_pv^T)(0,0) + ..., flip the '+' of the 2nd term
    m = re.search(r"(s->P\[0\] = P0_0) \+ ", text)
    assert m
    c_file.write_text(text[:m.end(1)] + " - " + text[m.end():])
    cf = CFilter(compile_c([c_file], src / "lib.so"), gen)
    rec = recording(name)
    u, z, glob = inputs_with_faults(rec)
    py = run_python(kernel_for(name), rec, u, z, glob)
    c = run_c(cf, rec, u, z, glob)
    err = block_errors(c, py)
    assert err["P_p"] > 1e-3 and err["pose"] > 1e-6, err


@needs_cc
@pytest.mark.parametrize("single", [False, True], ids=["float64", "float32"])
def test_every_generated_file_compiles_strict_and_uses_only_sqrt_sin_cos_atan2(single, tmp_path):
    allowed = {f + ("f" if single else "") for f in LIBM_FUNCTIONS}
    nm = shutil.which("nm")
    for name in SUPPORTED:
        gen = export_c(name, tmp_path, single)
        c_file = tmp_path / f"{gen.prefix[6:]}.c"
        compile_c([c_file], tmp_path / f"{name}.o", shared=False, extra=["-c", "-pedantic"])   # -O2
        # symbols the source itself needs (at -O1+ GCC may merge a sin and a cos into glibc's sincos)
        obj = compile_c([c_file], tmp_path / f"{name}_O0.o", opt="-O0", shared=False, extra=["-c", "-pedantic"])
        text = c_file.read_text() + (tmp_path / f"{gen.prefix[6:]}.h").read_text()
        assert "malloc(" not in text and "pow(" not in text
        if nm:
            undefined = set(subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True,
                                           check=True).stdout.split()) - {"U"}
            assert undefined <= allowed, (name, undefined - allowed)
        # the C calls nothing else: every identifier before '(' is a libm function, ours, or a C keyword
        code = re.sub(r"/\*.*?\*/", "", c_file.read_text(), flags=re.S)
        calls = set(re.findall(r"\b([A-Za-z_]\w*)\s*\(", code))
        ours = {f"{gen.prefix}_{s}" for s in ("init", "covariance", "local_step", "ra", "event",
                                              "global_correct", "finite")}
        assert calls <= allowed | ours | {"if", "return", "for"}, calls - allowed - ours


def test_state_struct_is_fixed_and_packed():
    """KF2*: 5 states + 9 stored covariance entries (pose block 6, velocity block 3, no cross terms);
    EKF5s4m keeps the pose-velocity cross covariance (15 entries)."""
    from evloc_drake.codegen import generate_c
    assert [len(generate_c(kernel_for(n), n).layout) for n in ("KF2s4m", "KF2e4m", "EKF5s4m")] == [9, 9, 15]


def test_cli_export_c(tmp_path, capsys):
    from evloc_drake.cli import main
    assert main(["export-c", "KF2e4m", "--out", str(tmp_path), "--float32"]) == 0
    h = (tmp_path / "kf2e4m.h").read_text()
    assert "typedef float evloc_kf2e4m_real;" in h and "EVLOC_KF2E4M_P_PACKED 9" in h
    assert (tmp_path / "kf2e4m.c").exists()
    for bad in ("UKF5s4m", "NOPE"):
        assert main(["export-c", bad, "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "export-c covers: KF2s4m" in err


def test_cli_export_c_without_sympy_is_one_line(tmp_path, capsys, monkeypatch):
    """After a plain ``pip install .`` (no sympy) ``evloc export-c`` says which extra to install, in one
    line with exit 2 (it was a ModuleNotFoundError traceback: sympy is imported by the generator)."""
    import sys
    from evloc_drake.cli import main
    monkeypatch.setitem(sys.modules, "sympy", None)          # import sympy raises ImportError
    for mod in [m for m in sys.modules if m.startswith("evloc_drake.codegen.")]:
        monkeypatch.delitem(sys.modules, mod)
    assert main(["export-c", "KF2s4m", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "evloc-drake[codegen]" in err, err


@needs_cc
@pytest.mark.parametrize("name", ["CEKF5s4m", "EKF5s7m"])
def test_other_covered_kernels_match_on_the_differential_recording(name, tmp_root):
    """CascadeEKF (Alg 5/9) and InputAssignedEKF read sequentially (Alg 3): same model and ports as
    EKF5s4m, so its recorded inputs drive them too (float64)."""
    rec = recording("EKF5s4m")
    py, c, ev_py = compare(name, False, tmp_root, rec)
    err = block_errors(c, py)
    assert max(err.values()) <= TOL[False], err
    np.testing.assert_array_equal(c["ev"], ev_py)
    np.testing.assert_array_equal(c["flags"], py["flags"])
