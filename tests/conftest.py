"""Shared test helpers."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _interrupt_demo(args, ready: Path, *, settle: float, sig=signal.SIGINT, start_timeout: float = 90.0,
                    stop_timeout: float = 180.0):
    """Start ``evloc hil demo ARGS`` in its own session, wait for ``ready`` to exist, ``settle`` s more, send
    ``sig``; returns (returncode, stdout, stderr). The whole session is killed if it outlives the test."""
    p = subprocess.Popen([sys.executable, "-m", "evloc_drake.cli", "hil", "demo", *map(str, args)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + start_timeout
        while time.monotonic() < deadline and not ready.exists():
            time.sleep(0.2)
        time.sleep(settle)
        p.send_signal(sig)
        so, se = p.communicate(timeout=stop_timeout)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    return p.returncode, so, se


@pytest.fixture
def interrupt_demo():
    return _interrupt_demo
