"""A silent brick across processes (issue 12, item 3): the NXT emulator's link is cut both ways for 3 s
(``--silence``: no frame out, no MOTOR_CMD in, so the brick's command timeout stops its motors, as with an
unplugged cable); the status line says the CAN link is silent, the estimate's covariance grows, the
event-based request fires (and goes unanswered: the camera answering is the brick's); the position error
stays inside the grown 3-sigma ellipse and the camera corrections resume after the silence.

Before the cut was two-way the brick kept obeying the bridge's MOTOR_CMD while sending nothing: the
navigator, its estimate frozen short of a corner, kept commanding the turn, and the robot spun about 2.4 rad
in place. A frozen estimate's first-order covariance grows along its heading only (the missing-velocity
model, ``estimation/missing_velocity.py``, assumes the PWM is gone), so the error left the 3-sigma ellipse
(Mahalanobis 17-22 on an idle machine, not a matter of load), and the heading error of 2.4 rad kept the
camera fixes out for the rest of the run."""
import io
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evloc_drake.bridge.can import LINK_STATUS
from evloc_drake.bridge.demo import (Status, _Signals, bridge_errors, free_port, run_bridge, stop_process,
                                     truth_alignment)
from evloc_drake.scenarios.config import Scenario
from evloc_drake.systems.ports import FILTER_STATS

ROOT = Path(__file__).resolve().parents[1]
TS = Scenario().Ts
PY = sys.executable
SILENT_FROM, SILENT_FOR = 8.0, 3.0         # emulator clock [s]; the bridge starts ~2 s later

stop = stop_process


@pytest.fixture(scope="module")
def silent_run(tmp_path_factory):
    """One 13-s bridge run against an NXT emulator (camera answering) that is silent for 3 s."""
    tmp_path = tmp_path_factory.mktemp("silence")
    sc = Scenario(name="silence", duration=13.0, global_sensor="camera")
    sc.trigger.ra_lim = 0.05       # camera corrections from ~2 s on, so that the silence interrupts them
    from evloc_drake.bridge.demo import start_pose
    x0 = start_pose(sc)
    port = free_port()
    procs = []
    try:
        procs.append(subprocess.Popen([PY, "-m", "can_remote", "-i", "virtual", "-c", f"sil{port}", "-H",
                                       "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 15
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "can_remote did not start"
                time.sleep(0.05)
        url = f"remote:ws://127.0.0.1:{port}/"
        nxt = subprocess.Popen([PY, "-m", "evloc_drake.hil.devices.nxt", "--can", url, "--camera",
                                "--x0", *map(str, x0), "--silence", str(SILENT_FROM), str(SILENT_FOR),
                                "--truth-log", str(tmp_path / "truth.npy"), "--summary", str(tmp_path / "nxt.json")],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        procs.append(nxt)
        deadline = time.monotonic() + 30
        while "ready" not in nxt.stderr.readline():
            assert nxt.poll() is None and time.monotonic() < deadline, "the NXT emulator did not start"
        buf = io.StringIO()
        with _Signals() as signals:
            res = run_bridge(sc, can=url, mavlink=None, duration=13.0, record_dir=None,
                             status=Status(13.0, stream=buf, every=0.5), signals=signals, boot_timeout=2.5)
    finally:
        for p in reversed(procs):
            stop(p)
    w0 = json.loads((tmp_path / "nxt.json").read_text())["t_wall0"]
    t0 = w0 + SILENT_FROM - res.realtime.wall_start       # the silence on the bridge's clock
    t1 = t0 + SILENT_FOR
    P = res.pose_cov.reshape(-1, 3, 3)
    sig = np.sqrt(P[:, 0, 0] + P[:, 1, 1])
    silent = res.logs["can_status"][:, LINK_STATUS.index("silent")] > 0
    req = res.logs["request"][:, 0]
    corr = res.logs["stats"][:, FILTER_STATS.global_corrections]
    print(buf.getvalue())
    for k in range(0, len(res.t), 10):
        print(f"{res.t[k]:5.2f} silent {int(silent[k])} sigma {sig[k]:.4f} request {req[k]:.0f} "
              f"corrections {corr[k]:.0f}")
    return dict(res=res, t0=t0, t1=t1, sig=sig, silent=silent, req=req, corr=corr, lines=buf.getvalue().splitlines(),
                truth=tmp_path / "truth.npy")


def test_silent_brick_is_shown_and_the_covariance_grows(silent_run):
    r = silent_run
    res, t0, t1, sig, silent = r["res"], r["t0"], r["t1"], r["sig"], r["silent"]
    assert any("CAN SILENT" in ln for ln in r["lines"]), "the status line never said the link was silent"
    assert any("CAN ok" in ln for ln in r["lines"][-3:])
    # flagged within a second of the silence, cleared after it, one silence counted
    assert silent.any() and t0 <= res.t[silent].min() <= t0 + 1.0 and res.t[silent].max() >= t1 - 0.5
    assert res.logs["can_status"][-1, LINK_STATUS.index("silences")] == 1 and not silent[-1]
    during = (res.t >= t0 + 0.5) & (res.t <= t1)
    i0, i1 = np.argmax(during), len(during) - 1 - np.argmax(during[::-1])
    assert sig[i1] > 1.5 * sig[i0], (sig[i0], sig[i1])
    # the event fires while silent (nobody answers)
    assert r["req"][during].max() > 0.5
    assert r["corr"][np.searchsorted(res.t, t0)] > 0          # there were corrections before it
    assert np.all(np.isfinite(res.estimate))


def test_error_while_silent_stays_within_the_grown_3_sigma(silent_run):
    r = silent_run
    res = r["res"]
    # the estimate at a tick describes the pose some frames earlier, by a wall-clock lag that grows with the
    # machine's load (25 ms quiet, 125 ms under the suite): the truth is taken at the run's measured lag
    # (demo.truth_alignment), so that a lag against a small covariance just before the cut is not counted
    shift, _ = truth_alignment(res, r["truth"], TS)
    err, e, Pxy = bridge_errors(res, r["truth"], with_cov=True, shift=shift)
    tw = res.realtime.wall_start + res.t - shift
    tr_ = np.load(r["truth"])
    ok = (tw >= tr_[0, 0]) & (tw <= tr_[-1, 0])
    d = ((res.t >= r["t0"]) & (res.t <= r["t1"]))[ok]
    m2 = np.einsum("ni,nij,nj->n", e[d], np.linalg.inv(Pxy[d]), e[d])
    print(f"silence {r['t0']:.2f}-{r['t1']:.2f} s (truth lag {shift * 1e3:.0f} ms): error max {err[d].max():.3f} m, "
          f"Mahalanobis max {np.sqrt(m2.max()):.2f}")
    assert np.all(m2 <= 9.0), np.sqrt(m2.max())
    # the brick stopped: its motors run on for --cmd-timeout (0.5 s) and decay with tau, so it moves at most
    # about 0.14 m/s * (0.5 + 0.12) s = 9 cm in the cut (the spinning robot of a one-way cut moved 0.3 m)
    inside = (tr_[:, 0] >= res.realtime.wall_start + r["t0"]) & (tr_[:, 0] <= res.realtime.wall_start + r["t1"])
    moved = np.hypot(*(tr_[inside][-1, 1:3] - tr_[inside][0, 1:3]))
    turned = abs(np.unwrap(tr_[inside, 3])[-1] - tr_[inside, 3][0])
    print(f"the brick moved {moved:.3f} m and turned {turned:.3f} rad in the cut")
    assert moved < 0.12 and turned < 0.5, (moved, turned)
    # then the innovation gate accepts the camera again: the corrections resume after the silence
    corr = r["corr"]
    assert corr[-1] > corr[np.searchsorted(res.t, r["t1"])]
