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

WALL_CLOCK_FILES = {
    "test_bridge_gates.py", "test_bridge_mavlink.py", "test_gps_truth_heading.py", "test_hil_ackermann.py",
    "test_hil_cli.py", "test_hil_coop.py", "test_hil_demo.py", "test_hil_e2e.py", "test_hil_latency.py",
    "test_hil_silence.py", "test_hil_start_pose.py", "test_meshcat.py", "test_onarrival.py", "test_recordings.py"}
"""Test files paced by the wall clock (the bridge, its emulators, Meshcat)."""


LONGEST_FIRST = (
    "test_coop10_trade_off_ends_and_no_divergence", "test_innovation_scale_learns_the_missing_process_noise",
    "test_coop5_full_run_meets_the_message_target_and_stays_bounded", "test_covariance_spd_over_long_run",
    "test_coop5_opportunistic_exchange_keeps_seed_2_bounded", "test_nees_two_robot_chain_is_consistent_over_seeds",
    "test_square_diagram_meets_each_budget_within_10_percent")
"""The longest tests (1-5 min each on this 2-core machine), started first so that none is left running alone
at the end of a parallel run."""


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """On ``pytest -n 2 --dist loadgroup`` (the README's command), the wall-clock tests (the files above and
    ``@pytest.mark.wallclock``) run one after another on one worker, so no two of them share the machine's
    two cores with each other's processes; the other worker runs the rest, the longest first. (First among
    the hooks: pytest-xdist reads the group marks in its own.)"""
    for item in items:
        if item.path.name in WALL_CLOCK_FILES or item.get_closest_marker("wallclock"):
            item.add_marker(pytest.mark.xdist_group("wall_clock"))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(getattr(item, "originalname", item.name), len(rank)))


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
