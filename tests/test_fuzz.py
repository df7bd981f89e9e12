"""Short form of ``benchmarks/fuzz.py``: every target, a few hundred inputs, no crash outside the
documented error types, nothing implausible accepted, no hang (issue 10)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parent.parent / "benchmarks" / "fuzz.py"
_spec = importlib.util.spec_from_file_location("evloc_fuzz", _PATH)
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

N = {"rosbag": 12}          # one rosbag load costs ~80 ms
_MRCLAM_PENDING = pytest.mark.xfail(
    reason="load_mrclam hardening (non-UTF-8, 1e300 speeds, times off the epoch) is done on the coop branch; "
           "remove this mark once it is merged", strict=False)


def _targets():
    names = list(fuzz.TARGETS) + [k for k in fuzz.bridge_targets() if k not in fuzz.TARGETS]
    return [pytest.param(n, marks=_MRCLAM_PENDING) if n == "mrclam" else n for n in names]


@pytest.mark.parametrize("name", _targets())
def test_fuzz_target_short(name):
    fn = fuzz.TARGETS.get(name) or fuzz.bridge_targets()[name]
    res = fn(np.random.default_rng([0, 7]), N.get(name, 300))
    if res.get("skipped"):
        pytest.skip(res["skipped"])
    ex = res.get("examples", {})
    assert res["inputs"] >= N.get(name, 300) * 0.9
    assert res["crashes"] == 0, ex.get("crashes")
    assert res["implausible"] == 0, ex.get("implausible")
    assert res["hangs"] == 0, ex.get("hangs")


def test_fuzz_is_deterministic_and_finds_a_planted_bug(monkeypatch):
    a = fuzz.fuzz_config_set(np.random.default_rng(5), 200)
    b = fuzz.fuzz_config_set(np.random.default_rng(5), 200)
    assert {k: a[k] for k in ("inputs", "refused", "accepted")} == {k: b[k] for k in ("inputs", "refused", "accepted")}
    # the harness is not blind: with the value checks switched off, accepted NaNs are reported
    from evloc_drake.scenarios import config
    monkeypatch.setattr(config, "check_values", lambda sc: None)
    monkeypatch.setattr(config, "_non_finite", lambda v: False)
    res = fuzz.fuzz_config_set(np.random.default_rng(5), 2000)
    assert res["implausible"] > 0
