"""The short form of the bridge fuzz benchmark (``python benchmarks/fuzz_bridge.py``): every target,
a few hundred random and mutated inputs each, no crash, no hang, nothing implausible fused."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "fuzz_bridge", Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_bridge.py")
fuzz_bridge = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz_bridge)


@pytest.mark.parametrize("name", sorted(fuzz_bridge.TARGETS))
def test_fuzz_target_short(name):
    r = fuzz_bridge.TARGETS[name](np.random.default_rng(7), 300)
    assert r["inputs"] == 300
    assert r["crashes"] == 0 and r["implausible"] == 0 and r["hangs"] == 0, r
    assert r["accepted"] > 0          # the generator reaches the fused path, not only refusals
