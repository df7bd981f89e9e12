"""The periodic station's clock over the bridge (issue 12 item 10). Each robot's bridge runs its own
station; ``HilStation.advance`` starts its 50 ms tick half a period after its robot's sensor frames
(``station.lock_phase``), so the frame-to-estimate latency is Ts/2 plus the publisher's 1 ms and a drain
poll (<= 5 ms), whatever the robot's send phase. ``benchmarks/bridge_latency.py`` measures it for 10
robots at 20 Hz; here 3 robots whose frames are a third of a period apart, for a few seconds."""
import importlib.util
from pathlib import Path

import pytest

from evloc_drake.bridge.station import WRITE_OFFSET

TS = 0.05


@pytest.fixture(scope="module")
def bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bridge_latency.py"
    spec = importlib.util.spec_from_file_location("bridge_latency", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_periodic_stations_tick_half_a_period_after_their_own_robots_frames(bench):
    """Every station locks, and every robot's median latency is Ts/2 + WRITE_OFFSET = 26 ms plus thread
    wake-ups (up to ~10 ms on a loaded machine): 25-40 ms, the same for all three robots within 8 ms. The
    robots send 0, Ts/3 and 2 Ts/3 apart, so ticks shared by the stations or not locked (the injected
    bug: lock_phase returning at once) put the robots' medians at least Ts/3 = 16.7 ms apart."""
    r = bench.latency(n_robots=3, duration=4.0, mode="periodic", phase="spread")
    assert r["stations"] == 3 and r["phase_locked"] == 3
    med = r["latency_p50_ms_per_robot"]
    lo = 1e3 * (TS / 2 + WRITE_OFFSET)
    assert all(lo - 1.0 <= m <= lo + 14.0 for m in med), med
    assert max(med) - min(med) < 8.0, med
    assert r["samples"] >= 3 * 8 and r["changes_not_seen"] == 0
