"""`evloc hil demo` end to end, as a user runs it: one command starts a can_remote server, the NXT
and GPS emulators and the bridge on 127.0.0.1, stops them all, and compares with the simulation of
the same diagram and seed. Subprocesses with bounded time; the machine is loaded, so the bounds on
pacing are loose and the error bound is relative to the paired simulation."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie is gone as far as the user is concerned (its parent exited)
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def test_demo_20s_corrects_and_tracks_the_simulation(tmp_path):
    out = tmp_path / "demo"
    # R_A,lim 0.1 so the first GPS correction comes at ~7 s rather than ~24 s (the 60-s default run)
    r = subprocess.run([PY, "-m", "evloc_drake.cli", "hil", "demo", "diagrams/differential_gps_hil.yaml",
                        "--duration", "20", "--out", str(out), "--set", "trigger.ra_lim=0.1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "hil_summary.json").read_text())
    print(json.dumps({k: v for k, v in s.items() if k not in ("bridge", "devices")}, indent=1))
    assert s["global_corrections"] > 0
    assert s["sim_global_corrections"] > 0
    assert s["cycles"] == 400
    assert s["mean_error_m"] <= max(2.0 * s["sim_mean_error_m"], s["sim_mean_error_m"] + 0.05), s
    assert s["missed_deadlines"] <= 0.25 * s["cycles"]
    assert s["overrides"] == ["trigger.ra_lim=0.1"]
    assert s["devices"]["gps"]["fixes"] > 40 and s["devices"]["nxt"]["commands"] > 300
    assert set(s["pids"]) == {"can_remote", "gps", "nxt"}
    assert all(gone(p) for p in s["pids"].values()), s["pids"]
    for f in ("can.asc", "mavlink.tlog", "estimates.npz"):
        assert (out / "rec" / f).stat().st_size > 0
    assert "HIL bridge" in r.stdout and "simulation" in r.stdout and str(out / "rec") in r.stdout
    # the pipeline's delay: +25 ms (Ts/2) on a quiet machine, up to 125 ms under the full suite's load (a
    # wall-clock figure, so only its range and its meaning are checked here; the known answer is below)
    assert -0.05 <= s["truth_alignment_s"] <= 0.3 and s["rmse_at_alignment_m"] <= s["rmse_m"] + 1e-12


def test_truth_alignment_finds_a_known_delay(tmp_path):
    """An estimate that is the truth 0.1 s late: the least RMSE is at a shift of 0.1 s, and 0 there."""
    from types import SimpleNamespace
    import numpy as np
    from evloc_drake.bridge.demo import bridge_errors, truth_alignment
    tw = 1000.0 + np.arange(0.0, 20.0, 0.01)
    truth = np.column_stack([tw, 0.2 * (tw - 1000.0), np.sin(tw - 1000.0), np.zeros_like(tw)])
    np.save(tmp_path / "truth.npy", truth)
    t = np.arange(1.0, 19.0, 0.05)
    est = np.column_stack([0.2 * (t - 0.1), np.sin(t - 0.1), np.zeros_like(t)])
    res = SimpleNamespace(t=t, estimate=est, realtime=SimpleNamespace(wall_start=1000.0))
    shift, rmse = truth_alignment(res, tmp_path / "truth.npy", 0.05)
    assert shift == 0.1 and rmse < 1e-4
    assert np.sqrt(np.mean(bridge_errors(res, tmp_path / "truth.npy") ** 2)) > 0.05


def test_demo_sigterm_stops_everything_and_still_writes_the_summary(tmp_path, interrupt_demo):
    out = tmp_path / "demo"
    rc, so, se = interrupt_demo(["--duration", "120", "--out", out], out / "rec" / "can.asc", settle=6.0,
                                sig=signal.SIGTERM)
    assert rc == 0, se[-3000:]
    s = json.loads((out / "hil_summary.json").read_text())
    assert s["stopped_by"] == "SIGTERM"
    assert 3.0 < s["duration_s"] < 60.0
    assert all(gone(q) for q in s["pids"].values())
    assert (out / "rec" / "mavlink.tlog").stat().st_size > 0
    assert (out / "rec" / "can.asc").read_text().rstrip().endswith("End TriggerBlock")
    assert (out / "rec" / "estimates.npz").exists()
