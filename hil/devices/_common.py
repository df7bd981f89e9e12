"""Shared plumbing of the device emulators: bus opening, paced loops, clean shutdown."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time

import can


class Stop:
    """Set by SIGTERM / SIGINT so a device leaves its loop and closes its sockets."""

    def __init__(self):
        self.flag = False
        signal.signal(signal.SIGTERM, self._set)
        signal.signal(signal.SIGINT, self._set)

    def _set(self, *_):
        self.flag = True


def open_can(spec: str) -> can.BusABC:
    """``INTERFACE:CHANNEL`` -> a python-can bus (``remote:ws://127.0.0.1:PORT/``, ``virtual:x``)."""
    interface, _, channel = spec.partition(":")
    return can.Bus(interface=interface, channel=channel)


def frame(db, name: str, robot_id: int, values: dict) -> can.Message:
    m = db.get_message_by_name(name)
    return can.Message(arbitration_id=m.frame_id + robot_id, is_extended_id=False,
                       data=m.encode(values, strict=False))


class Pacer:
    """Wall-clock ticks at ``period``; never drifts, skips ticks it missed (and counts them)."""

    def __init__(self, period: float, start: float | None = None, skip: bool = True):
        """``start``: the ``time.monotonic()`` of tick 0 (None: now); ``skip=False``: a late tick is
        run at once, never skipped (a lock-step catches up instead)."""
        self.period = period
        self.skip = skip
        self.t0 = time.monotonic() if start is None else float(start)
        self.k = 0
        self.missed = 0

    def wait(self, first: bool = False) -> float:
        """Sleep to the next tick (``first``: to tick 0 itself); a tick already more than a period
        past is skipped and counted."""
        self.k += 0 if first else 1
        target = self.t0 + self.k * self.period
        now = time.monotonic()
        if now < target:
            time.sleep(target - now)
        elif self.skip and now - target > self.period:
            skip = int((now - target) / self.period)
            self.missed += skip
            self.k += skip
        return time.monotonic() - self.t0


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring kept as written, every option's default shown."""


def base_parser(desc: str, prog: str | None = None) -> argparse.ArgumentParser:
    """``desc``: the emulator's module docstring; ``prog``: ``python -m evloc_drake.hil.devices.X``."""
    from evloc_drake.validation import OneLineArgumentParser
    p = OneLineArgumentParser(prog=prog, description=desc, formatter_class=HelpFormatter)
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run (0: until SIGTERM)")
    p.add_argument("--summary", default=None, help="write a JSON summary here at exit (also printed to stderr)")
    return p


def write_summary(path: str | None, summary: dict) -> None:
    text = json.dumps(summary, indent=1, sort_keys=True)
    if path:
        with open(path, "w") as f:
            f.write(text)
    print(text, file=sys.stderr, flush=True)
