"""`evloc hil` as a user meets it: help with defaults, --set, and one-line errors (exit code 2, no
traceback) for bad endpoints, a refused connection and a port in use. Subprocesses, bounded time."""
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def evloc(*args, timeout=90, cwd=None):
    return subprocess.run([PY, "-m", "evloc_drake.cli", *map(str, args)], cwd=cwd or ROOT,
                          capture_output=True, text=True, timeout=timeout)


def one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("args, needles", [
    (["--can", "foo:bar"], ["--can 'foo:bar'", "no interface 'foo'", "remote:ws://"]),
    (["--can", "foobar"], ["--can 'foobar'", "INTERFACE:CHANNEL"]),
    (["--can", "remote:ws://127.0.0.1:1/"], ["127.0.0.1:1", "connection refused", "python -m can_remote"]),
    (["--can", "virtual:x", "--mavlink", "serial:/dev/ttyUSB0"], ["--mavlink 'serial:/dev/ttyUSB0'", "udpin:"]),
    (["--can", "virtual:x", "--mavlink", "udpin:127.0.0.1:notaport"], ["HOST:PORT"]),
    (["--can", "virtual:x", "--mavlink", "tcp:127.0.0.1:1"], ["tcp:127.0.0.1:1", "connection refused"]),
    (["--can", "virtual:x", "--set", "nosuchfield=1"], ["nosuchfield"]),
    (["--can", "virtual:x", "--set", "robot.kind=ackermann", "--set", "filter.name=KF2e4m", "--set",
      "robot.steer_offset=0.01"], ["robot.steer_offset = 0.01", "bridge"]),
])
def test_bad_endpoint_is_one_line_exit_2(tmp_path, args, needles):
    one_line_error(evloc("hil", "run", *args, "--duration", 0.3, "--out", tmp_path), *needles)


def test_mavlink_port_in_use_is_named(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        # the holder uses SO_REUSEADDR as pymavlink does: the bridge must still not share the port
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = evloc("hil", "run", "--can", "virtual:x", "--mavlink", f"udpin:127.0.0.1:{port}",
                  "--duration", 0.3, "--out", tmp_path)
    one_line_error(r, f"udpin:127.0.0.1:{port}", "already in use")


def test_set_is_not_taken_for_setpoints_and_applies(tmp_path):
    # --set used to be parsed as an abbreviation of --setpoints ("unrecognized arguments")
    r = evloc("hil", "run", "--can", "virtual:hilcli", "--set", "global_sensor=gps", "--set", "Ts=0.1",
              "--duration", 0.5, "--out", tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "hil_run_summary.json").exists()
    one_line_error(evloc("hil", "run", "--can", "virtual:x", "--set", "global_sensor=sonar",
                         "--duration", 0.3, "--out", tmp_path), "global_sensor")


def test_help_of_hil_subcommands_and_emulators_shows_defaults():
    r = evloc("hil", "run", "--help", timeout=60)
    assert r.returncode == 0 and "evloc hil run" in r.stdout and "--can" in r.stdout
    assert "export-c" not in r.stdout                 # not the general help
    for opt in ("--duration", "--set", "--robot-id", "--out"):
        assert opt in r.stdout
    assert "(default: 60.0)" in r.stdout
    d = evloc("hil", "demo", "--help", timeout=60)
    assert d.returncode == 0 and "(default: differential_gps_hil.yaml)" in d.stdout
    # every emulator, as a module of the installed package, from a folder that is not the repo
    for name in ("nxt", "gps", "igep", "controller"):
        e = subprocess.run([PY, "-m", f"evloc_drake.hil.devices.{name}", "--help"], cwd="/",
                           capture_output=True, text=True, timeout=60)
        assert e.returncode == 0, e.stderr[-1000:]
        opts = [ln for ln in e.stdout.splitlines() if ln.strip().startswith("--")]
        assert opts
        # ArgumentDefaultsHelpFormatter adds the default to every option that has help text
        assert e.stdout.count("(default:") >= len(opts) - 1, (name, e.stdout)


def test_recording_manifest_replays_itself_and_refuses_a_mismatch(tmp_path):
    rec = tmp_path / "rec"
    r = evloc("hil", "run", "diagrams/differential_gps_hil.yaml", "--can", "virtual:manifest",
              "--set", "trigger.ra_lim=0.3", "--duration", 1.0, "--record", rec, "--out", tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    import json
    m = json.loads((rec / "manifest.json").read_text())
    assert m["overrides"] == ["trigger.ra_lim=0.3"] and m["scenario"]["trigger"]["ra_lim"] == 0.3
    assert m["flags"]["can"] == "virtual:manifest" and (rec / "diagram.yaml").is_file()
    # no FILE: the recorded diagram and overrides are used, and the replay is exact
    ok = evloc("hil", "replay", "--record", rec, "--out", tmp_path)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert json.loads((tmp_path / "hil_replay_summary.json").read_text())["max_abs_diff_vs_recorded"] == 0.0
    assert ok.stdout.startswith("replay reproduces the recorded estimates exactly") and "warning" not in ok.stdout
    # a damaged recording replays, and says so: the difference and the dropped lines
    bad = tmp_path / "bad"
    shutil.copytree(rec, bad)
    asc = (bad / "can.asc").read_bytes()
    (bad / "can.asc").write_bytes(asc[:len(asc) // 3])
    hurt = evloc("hil", "replay", "--record", bad, "--out", tmp_path)
    assert hurt.returncode == 0, hurt.stderr[-2000:]
    assert "warning: lines dropped" in hurt.stdout, hurt.stdout
    # a missing or empty folder is one line
    one_line_error(evloc("hil", "replay", "--record", tmp_path / "nothing"), "no such folder")
    (tmp_path / "empty").mkdir()
    one_line_error(evloc("hil", "replay", "--record", tmp_path / "empty"), "holds no recording")
    # the same diagram and overrides given explicitly are accepted
    same = evloc("hil", "replay", "diagrams/differential_gps_hil.yaml", "--set", "trigger.ra_lim=0.3",
                 "--record", rec, "--out", tmp_path)
    assert same.returncode == 0, same.stderr[-2000:]
    # another diagram, a missing override or another robot id is refused, naming what differs
    one_line_error(evloc("hil", "replay", "diagrams/differential_square_30min.yaml", "--record", rec,
                         "--out", tmp_path), "global_sensor", "recorded 'gps'", "without FILE")
    one_line_error(evloc("hil", "replay", "diagrams/differential_gps_hil.yaml", "--record", rec,
                         "--out", tmp_path), "trigger.ra_lim", "recorded 0.3")
    one_line_error(evloc("hil", "replay", "--record", rec, "--set", "trigger.ra_lim=3", "--out", tmp_path),
                   "the scenario differs from the recording's: trigger.ra_lim (recorded 0.3, given 3")
    one_line_error(evloc("hil", "replay", "--record", rec, "--robot-id", 3, "--out", tmp_path),
                   "--robot-id 3 (recorded 0)")
