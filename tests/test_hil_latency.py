"""The periodic station's clock over the bridge (issue 12 item 10). Each robot's bridge runs its own
station; ``HilStation.advance`` starts its 50 ms tick half a period after its robot's sensor frames
(``station.lock_phase``), so the frame-to-estimate latency is Ts/2 plus the publisher's 1 ms and the
poll Ts/4 before the tick, whatever the robot's send phase. ``benchmarks/bridge_latency.py`` measures it for 10
robots at 20 Hz; here 4 robots whose frames are a quarter period apart, for a few seconds."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from evloc_drake.bridge.station import WRITE_OFFSET

TS = 0.05


_RUN = """
import importlib.util, json, sys
spec = importlib.util.spec_from_file_location("bridge_latency", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
r = mod.latency(n_robots=4, duration=5.0, mode="periodic", phase="spread")
keys = ("stations", "phase_locked", "tick_phase_ms_per_robot", "latency_p50_ms_per_robot", "samples",
        "changes_not_seen")
print(json.dumps({k: r[k] for k in keys}))
"""


def _periodic_run():
    """One run of the benchmark in a fresh interpreter: threads left by other tests in this process
    (notifiers, servers) would take the GIL from the stations' wake-ups."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bridge_latency.py"
    out = subprocess.run([sys.executable, "-c", _RUN, str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_periodic_stations_tick_half_a_period_after_their_own_robots_frames():
    """Every station locks, and its tick (its paced clock's reference) falls Ts/2 = 25 ms after its robot's
    scheduled sends, within 12 ms, for at least 3 of the 4 robots (a thread that wakes late from the
    lock's sleep on this loaded 2-core machine starts its clock late: one outlier is allowed); the
    robots' median latencies are below Ts/2 + WRITE_OFFSET + a period. The robots send Ts/4 apart, so
    ticks shared by the stations or not locked (the injected bug: the lock returning at once) put at most
    2 of them within 12 ms of Ts/2."""
    for attempt in range(3):              # wall clock on a shared machine: more runs before failing
        r = _periodic_run()
        assert r["stations"] == 4 and r["phase_locked"] == 4
        phases = r["tick_phase_ms_per_robot"]
        if sum(abs(p - 1e3 * TS / 2) < 12.0 for p in phases) >= 3:
            break
    else:
        pytest.fail(f"ticks not Ts/2 after their robots' frames in three runs: {phases}")
    lo = 1e3 * (TS / 2 + WRITE_OFFSET)
    assert all(0.0 < m < lo + 50.0 for m in r["latency_p50_ms_per_robot"]), r["latency_p50_ms_per_robot"]
    assert r["samples"] >= 4 * 10 and r["changes_not_seen"] <= 0.1 * r["samples"]


def test_a_clock_that_wakes_late_starts_a_whole_period_later(monkeypatch):
    """A station thread that wakes 30 ms late from its phase-lock sleep (seen on this loaded machine:
    two of four stations 26-35 ms off) starts its paced clock on the locked phase of a later period,
    not 30 ms off it (the bug: starting where it woke)."""
    import time as _time

    from evloc_drake.bridge import clock

    real_sleep = _time.sleep
    late = [0.03]

    def sleep_late(d):
        real_sleep(d + (late.pop() if late else 0.0))

    monkeypatch.setattr(clock.time, "sleep", sleep_late)
    start_at = _time.perf_counter() + 0.02
    clock._sleep_to_phase(start_at, TS)
    off = (_time.perf_counter() - start_at) % TS
    assert off < clock.START_TOLERANCE * TS + 0.004, f"{1e3 * off:.1f} ms off the locked phase"
    assert not late
