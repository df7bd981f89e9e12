"""The budget benchmark's statistics (``benchmarks/budget.py``): the monotone fit of the fixed-limit curve
and the paired bootstrap of the budget / best-fixed ratio, against known answers."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location("budget_bench",
                                               Path(__file__).resolve().parents[1] / "benchmarks" / "budget.py")
_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_bench)
isotonic_decreasing, monotone_curve = _bench.isotonic_decreasing, _bench.monotone_curve
paired_change, paired_ratio, verdict = _bench.paired_change, _bench.paired_ratio, _bench.verdict


def test_isotonic_fit_pools_the_violators_and_keeps_a_monotone_sequence():
    np.testing.assert_allclose(isotonic_decreasing([1, 2, 3, 4], [4, 3, 3.5, 1]), [4, 3.25, 3.25, 1])
    np.testing.assert_allclose(isotonic_decreasing([4, 3, 2, 1], [1, 3.5, 3, 4]), [1, 3.25, 3.25, 4])
    # equal x are one point (their mean), whatever their order
    np.testing.assert_allclose(isotonic_decreasing([1, 2, 2, 3], [5, 1, 3, 0]), [5, 2, 2, 0])
    np.testing.assert_allclose(isotonic_decreasing([1, 2, 2], [3, 5, 1]), [3, 3, 3])   # a tie after a pool
    y = np.array([9.0, 7.0, 8.0, 3.0, 5.0, 1.0])
    np.testing.assert_allclose(isotonic_decreasing(np.arange(6), y), y.tolist()[:1] + [7.5, 7.5, 4, 4, 1])


def test_monotone_curve_is_exact_on_a_power_law_and_nan_outside_the_sweep():
    q = np.array([2.0, 4, 8, 16, 32])
    f = monotone_curve(q, 0.4 * q ** -0.75)
    assert f(2.0) == pytest.approx(0.4 * 2 ** -0.75)
    assert f(11.0) == pytest.approx(0.4 * 11 ** -0.75, rel=1e-12)      # linear in log-log: exact
    assert math.isnan(f(1.0)) and math.isnan(f(64.0)) and math.isnan(f(float("nan")))
    # one noisy point above its neighbours is pooled, not followed
    r = 0.4 * q ** -0.75
    r[2] *= 2.0                                     # 0.168 above 0.141 at 4 queries
    g = monotone_curve(q, r)
    assert g(8.0) == pytest.approx(math.exp(np.mean(np.log(r[1:3]))))
    assert g(4.0) == g(8.0) and g(4.0) < r[0] * 0.999


def _runs(qs, rmses):
    return [{"queries": q, "rmse": r} for q, r in zip(qs, rmses)]


def test_paired_ratio_known_answer_without_noise():
    """Fixed limits whose RMSE is 0.2 q^-1 on every seed, and budget runs 1.2x the curve at 20 queries:
    the ratio is 1.2 with zero spread (every resample gives it)."""
    seeds = 5
    fixed = {v: _runs([q] * seeds, [0.2 / q] * seeds) for v, q in zip([4, 2, 1, 0.5], [5, 10, 40, 80])}
    budget = _runs([20] * seeds, [1.2 * 0.2 / 20] * seeds)
    ratio, best, se, (lo, hi) = paired_ratio(budget, fixed, n_boot=200)
    assert ratio == pytest.approx(1.2) and best == pytest.approx(0.01)
    assert se == pytest.approx(0.0, abs=1e-12) and lo == pytest.approx(1.2) and hi == pytest.approx(1.2)


def test_paired_bootstrap_se_falls_as_one_over_root_n_and_pairing_cancels_a_seed_effect():
    """Per-seed RMSE lognormal (sd 0.3 in log) and independent: the SE of the ratio falls ~ 1/sqrt(n)
    (16 -> 64 seeds: halves, to 25 %). With a common seed factor (the same noise scales both the budget
    and the fixed runs of a seed) the paired ratio's SE is far below the unpaired one."""
    rng = np.random.default_rng(1)

    def case(n, common):
        s = np.exp(0.3 * rng.standard_normal(n)) if common else np.ones(n)
        fixed = {v: _runs([q] * n, 0.2 / q * s * (1 if common else np.exp(0.3 * rng.standard_normal(n))))
                 for v, q in zip([4, 2, 1, 0.5], [5, 10, 40, 80])}
        budget = _runs([20] * n, 0.01 * s * (1 if common else np.exp(0.3 * rng.standard_normal(n))))
        return paired_ratio(budget, fixed, n_boot=400)

    se16 = np.mean([case(16, False)[2] for _ in range(6)])
    se64 = np.mean([case(64, False)[2] for _ in range(6)])
    assert se64 / se16 == pytest.approx(0.5, rel=0.25)
    assert case(16, True)[2] < 0.01 < se16


def test_paired_change_and_verdict():
    a = _runs([10] * 4, [0.02, 0.04, 0.02, 0.04])
    b = _runs([10] * 4, [0.04, 0.08, 0.04, 0.08])
    ratio, se = paired_change(a, b)
    assert ratio == pytest.approx(0.5) and se == pytest.approx(0.0, abs=1e-12)
    assert verdict(1.0, 0.9, 1.05) == "holds" and verdict(1.3, 1.15, 1.5) == "fails"
    assert verdict(1.05, 0.9, 1.2) == "holds?" and verdict(1.15, 1.0, 1.3) == "fails?"


def test_reuse_redoes_a_cache_made_with_other_budget_defaults_or_revision(tmp_path, capsys):
    """``--reuse`` keeps a cached run only when the cache records the same budget config defaults and git
    revision (:func:`cache_meta`); otherwise one line on stderr and the run is redone (a 5-s run here)."""
    import json
    meta = _bench.cache_meta()
    assert meta["budget_defaults"]["start_due"] is True and meta["budget_defaults"]["turn_guard"] is True
    assert _bench.meta_mismatch({"_meta": meta}, meta) is None
    assert _bench.meta_mismatch({}, meta) == "no recorded defaults or revision"
    other = dict(meta, budget_defaults=dict(meta["budget_defaults"], start_due=False))
    assert _bench.meta_mismatch({"_meta": other}, meta) == "other budget_defaults"
    key, fake = "square|budget|8|1", {"queries": -1}
    args = ["--parts", "budget", "--budgets", "8", "--seeds", "1", "--conditions", "square", "--duration", "5",
            "--jobs", "1", "--out", str(tmp_path), "--reuse"]
    cache = tmp_path / "results.json"
    cache.write_text(json.dumps({"_meta": meta, key: fake}))
    assert _bench.main(args) == 0
    assert json.loads(cache.read_text())[key] == fake                     # the same: reused
    capsys.readouterr()
    cache.write_text(json.dumps({"_meta": other, key: fake}))
    assert _bench.main(args) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("budget.py")]
    assert len(err) == 1 and "--reuse ignores" in err[0] and "other budget_defaults" in err[0]
    saved = json.loads(cache.read_text())
    assert saved[key]["queries"] >= 0 and saved["_meta"] == meta          # redone, the new record
    stale = list(tmp_path.glob("results.stale-*.json"))                  # the old one kept aside
    assert len(stale) == 1 and json.loads(stale[0].read_text())[key] == fake
    assert _bench.meta_mismatch({"_meta": dict(meta, extra=1)}, meta) == "other extra"   # a key only the cache has


def test_reuse_with_report_only_leaves_a_mismatched_cache_in_place(tmp_path, capsys):
    """``--reuse --parts report`` on a cache from another revision runs nothing, so it must not move the
    cache aside: one line says how to redo it, the file stays, and the missing runs exit 2."""
    import json
    meta = _bench.cache_meta()
    other = dict(meta, budget_defaults=dict(meta["budget_defaults"], start_due=False))
    cache = tmp_path / "results.json"
    cache.write_text(json.dumps({"_meta": other, "square|budget|8|1": {"queries": -1}}))
    args = ["--parts", "report", "--budgets", "8", "--seeds", "1", "--conditions", "square", "--duration", "5",
            "--jobs", "1", "--out", str(tmp_path), "--reuse"]
    assert _bench.main(args) == 2
    err = capsys.readouterr().err
    assert "--reuse --parts fixed,budget,report to redo" in err and "runs missing" in err
    assert json.loads(cache.read_text())["_meta"] == other and not list(tmp_path.glob("results.stale*"))
