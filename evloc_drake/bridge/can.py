"""CAN bridge: Drake systems over a python-can ``Bus`` and a cantools DBC.

The trio mirrors Drake's LCM systems (``LcmInterfaceSystem`` / ``LcmSubscriberSystem`` /
``LcmPublisherSystem``). Python cannot override ``DoCalcNextUpdateTime``, so instead of
"schedule an event now when a frame waits" (LCM) the bridge uses the workable equivalent:

* :class:`CanInterface` owns the bus and one ``can.Notifier`` (one reader thread). The reader only
  sorts frames into per-id thread-safe inboxes and counts; it never raises (``on_error`` counts the
  exception, keeps its text and keeps the thread alive). A periodic unrestricted update copies the
  counters into the context, runs the watchdog (a silent link is flagged after ``watchdog_timeout``)
  and surfaces the reader errors on an abstract ``errors`` port.
* :class:`CanSubscriber` drains its inbox in a periodic unrestricted update, validates every frame
  (remote frames, DLC, decode, signal ranges from the DBC, duplicated / out-of-order sender
  stamps, restarts; a run of mutually consistent "out of order" frames re-synchronises)
  and keeps the last accepted signals in state. Each rejection is counted by reason.
* :class:`CanPublisher` encodes an input vector into a frame, periodically, per step or on change.

With ``record=`` every frame in and out goes to a python-can log (``.asc``, ``.blf``, ...) as it
is received (python-can's ``Message.timestamp``) or sent, error frames and unknown ids included, and a
replay index beside it (``can.asc.polls.npz``: the poll that counted and the poll that took each
received frame). An interface built with ``replay=`` hands out the same frames at the same polls, so
a replay reproduces the live estimates exactly (no thread, no wall clock involved).

Frame ids: the DBC holds the base ids of robot 0; robot k uses ``base + k`` (``hil/nxt.dbc``);
:func:`robot_id_range` derives the allowed k from the DBC. Inboxes are keyed by (id, extended):
a 29-bit frame never reaches an 11-bit subscriber. The NXT adapters (frames -> the core's ports)
are in :mod:`evloc_drake.bridge.nxt`.

The interface is a context manager (python-can ``Bus`` / ``Notifier`` style)::

    with CanInterface("virtual:evloc") as can_if:
        ...                      # bus and reader thread closed on exit
"""
from __future__ import annotations

import collections
import logging
import math
import os
import queue
import re
import time
from pathlib import Path
from typing import Iterable, Sequence

import can
import cantools
import numpy as np
from evloc_drake.bridge._layout import namedview
from pydrake.common.value import Value
from pydrake.systems.framework import EventStatus, LeafSystem

from evloc_drake.bridge._replay import (FrozenDict, FrozenTuple, RecordIndex, TimedQueues, align, drain,
                                        index_path, load_index)
from evloc_drake.bridge.clock import timed
from evloc_drake.models.params import TS

_log = logging.getLogger(__name__)

def _shipped_dbc() -> Path:
    """``hil/nxt.dbc``: inside the installed package (evloc_drake/hil) or in a source checkout."""
    here = Path(__file__).resolve()
    for cand in (here.parents[1] / "hil" / "nxt.dbc", here.parents[2] / "hil" / "nxt.dbc"):
        if cand.exists():
            return cand
    return here.parents[2] / "hil" / "nxt.dbc"


DEFAULT_DBC_PATH = Path(os.environ.get("EVLOC_NXT_DBC", _shipped_dbc()))
"""The NXT database shipped in ``hil/nxt.dbc`` (override with ``$EVLOC_NXT_DBC``)."""

LOG_MARKER_ID = 0x7FF
"""Id of the Tx marker frame written at t = 0 of every recording (log files are relative to it)."""

STAMP_MODULO = 65536
RESTART_GAP_S = 2.0
RESYNC_AFTER = 3
"""Consecutive "out of order" frames, each a forward step of the one before, after which the
subscriber re-synchronises on their stamp (one bit flip in T_MS then costs 3 frames, not 40)."""

#: CanInterface ``status`` vector layout.
LINK_STATUS = ("rx_frames", "unknown_id", "reader_errors", "silent", "silence_s",
               "silences", "tx_frames", "tx_errors", "error_frames")
#: CanSubscriber ``status`` vector layout: count, age [s], the rejection and event counters,
#: the sender stamp of the last accepted frame.
SUB_STATUS = ("count", "age", "wrong_dlc", "out_of_range", "out_of_order", "duplicate",
              "restarts", "decode_error", "gaps", "remote_frame", "resyncs", "last_stamp")
SUB_COUNTERS = SUB_STATUS[2:-1]
SubStatus = namedview("SubStatus", SUB_STATUS)
#: CanInterface discrete state (``status`` has ``silence_s`` where this has ``t_last_rx``).
LinkState = namedview("CanLinkState", ("rx_frames", "unknown_id", "reader_errors", "silent",
                                       "t_last_rx", "silences", "tx_frames", "tx_errors",
                                       "error_frames"))
#: CanSubscriber discrete state before the decoded values.
SubState = namedview("CanSubState", ("count", "t_last", *SUB_COUNTERS, "last_stamp", "has_stamp",
                                     "ooo_run", "ooo_stamp"))
assert SubState.get_fields()[:len(SUB_STATUS)] == ("count", "t_last", *SUB_STATUS[2:])


def load_dbc(dbc=None) -> cantools.database.can.Database:
    """A cantools database from ``None`` (the NXT default), a path, DBC text, or a Database."""
    if dbc is None:
        dbc = DEFAULT_DBC_PATH
    if isinstance(dbc, cantools.database.can.Database):
        return dbc
    text = str(dbc)
    if "BO_ " in text:
        return cantools.database.load_string(text, database_format="dbc")
    return cantools.database.load_file(text)


def robot_id_range(dbc=None) -> range:
    """The robot ids the DBC's id layout allows: robot k uses ``base + k``, so k must stay below the
    smallest gap between two base ids (16 for ``hil/nxt.dbc``: 0..15; robot 16's ENCODERS id
    would be robot 0's ENCODERS_ACK)."""
    ids = sorted(m.frame_id for m in load_dbc(dbc).messages)
    gap = min((b - a for a, b in zip(ids, ids[1:])), default=1)
    return range(0, gap)


def check_robot_id(robot_id, dbc=None) -> int:
    """``robot_id`` as an int, or ValueError naming the range the DBC allows."""
    ok = robot_id_range(dbc)
    try:
        k = int(robot_id)
    except (TypeError, ValueError):
        k = None
    if k is None or k != robot_id or k not in ok:
        raise ValueError(f"robot id {robot_id!r} is outside {ok.start}..{ok.stop - 1}: robot k uses "
                         f"the DBC's base id + k and the base ids are {ok.stop} apart")
    return k


def parse_can_spec(spec: str) -> tuple[str, str]:
    """Split ``INTERFACE:CHANNEL`` at the first colon (``remote:ws://127.0.0.1:5000/``)."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface:
        raise ValueError(f"CAN endpoint {spec!r} is not INTERFACE:CHANNEL "
                         "(e.g. virtual:evloc, socketcan:can0, remote:ws://127.0.0.1:54701/)")
    return interface, channel


def open_bus(spec: str, **kwargs) -> can.BusABC:
    """Open a python-can bus from ``INTERFACE:CHANNEL`` (any interface python-can knows)."""
    interface, channel = parse_can_spec(spec)
    return can.Bus(interface=interface, channel=channel, **kwargs)


class _Reader(can.Listener):
    """Notifier listener: sorts frames into inboxes; errors are counted, never raised."""

    def __init__(self, iface: "CanInterface"):
        self._iface = iface

    def on_message_received(self, msg: can.Message) -> None:
        self._iface._dispatch(msg)

    def on_error(self, exc: Exception) -> None:
        self._iface._reader_error(exc)
        time.sleep(0.02)  # a broken bus raises on every recv: do not spin


class CanInterface(LeafSystem):
    """Owns a python-can bus (or a log to replay); the hub the CAN subscribers and publishers use.

    Outputs: ``status`` (:data:`LINK_STATUS`), ``watchdog`` (1 while the link is silent for more
    than ``watchdog_timeout`` s of simulated time) and ``errors`` (abstract: the reader's
    exception texts, most recent last; their total count is ``status[reader_errors]``).
    """

    def __init__(self, bus: can.BusABC | str | None = None, *, dbc=None, poll_period: float = 0.005,
                 poll_offset: float = 0.0, watchdog_timeout: float = 0.3, record: str | os.PathLike | None = None,
                 replay: str | os.PathLike | None = None, keep_errors: int = 100,
                 shared_bus: bool = False, **bus_kwargs):
        super().__init__()
        self.dbc = load_dbc(dbc)
        self._shared_bus = bool(shared_bus)
        self.poll_period = float(poll_period)
        self.poll_offset = float(poll_offset)
        """The polls are at ``poll_offset + n poll_period``; subscribers and adapters use the same."""
        self.watchdog_timeout = float(watchdog_timeout)
        self._inboxes: dict[int, list[queue.SimpleQueue]] = {}
        self._watches: dict = {}          # (id, extended) -> [ArrivalWatch] (on-arrival mode)
        self._unclaimed: queue.SimpleQueue = queue.SimpleQueue()
        self._errors: collections.deque = collections.deque(maxlen=keep_errors)
        self._n_rx = 0
        self._n_unknown = 0
        self._n_reader_errors = 0
        self._n_error_frames = 0
        self._n_tx = 0
        self._n_tx_errors = 0
        self._writer = None
        self._index = None               # RecordIndex of a recording
        self._record_path = None
        self._t0 = 0.0
        self._replay = None
        self._notifier = None
        self.bus = None
        if replay is not None:
            if bus is not None:
                raise ValueError("give either a bus or replay=, not both")
            self._replay = _can_replay(replay)
        else:
            self.bus = open_bus(bus, **bus_kwargs) if isinstance(bus, str) else bus
            if self.bus is None:
                raise ValueError("CanInterface needs a bus, an INTERFACE:CHANNEL string or replay=")
        if record is not None:
            self._record_path = Path(record)
            self._writer = can.Logger(str(record))
            self._t0 = time.time()          # the marker's stamp: the log's time 0
            self._index = RecordIndex(self._t0)
            self._writer.on_message_received(can.Message(
                timestamp=self._t0, arbitration_id=LOG_MARKER_ID, is_extended_id=False, is_rx=False,
                data=b"EVLOC\x00\x00\x00"))
        self.replay_drops: dict = {}
        if self._replay is not None:
            self.replay_drops = self._replay.drops
        self._xi = self.DeclareDiscreteState(np.zeros(len(LinkState.get_fields())))
        self._ai = self.DeclareAbstractState(Value[object](FrozenTuple()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.poll_period, self.poll_offset,
                                                    timed("read", self._poll))
        self.DeclareVectorOutputPort("status", len(LINK_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareVectorOutputPort("watchdog", 1, self._calc_watchdog,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareAbstractOutputPort("errors", lambda: Value[object](()), self._calc_errors,
                                       prerequisites_of_calc={self.all_state_ticket()})
        if self.bus is not None and not self._shared_bus:
            self._notifier = can.Notifier(self.bus, [_Reader(self)], timeout=0.1)

    def dispatch(self, msg: can.Message) -> None:
        """Take one received frame (with ``shared_bus=True`` the caller's reader hands them over:
        several interfaces on one bus, e.g. one station per robot; the bus is then not closed here)."""
        self._dispatch(msg)

    # -- reader thread side ---------------------------------------------------------------
    def _dispatch(self, msg: can.Message) -> None:
        if self._index is not None:
            with self._index.lock:          # the record, its index entry and the count together
                stamp = self._log(msg, True, msg.timestamp)
                if msg.is_error_frame:
                    self._n_error_frames += 1
                    return
                self._index.add(msg, _key_text(msg), round(stamp - self._t0, 6))
                self._n_rx += 1
        elif msg.is_error_frame:
            self._n_error_frames += 1
            return
        else:
            self._n_rx += 1
        boxes = self._inboxes.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if boxes is None:
            self._n_unknown += 1
            self._unclaimed.put(msg)
            return
        for box in boxes:
            box.put(msg)
        for w in self._watches.get((msg.arbitration_id, bool(msg.is_extended_id)), ()):
            w.hit((msg.arbitration_id, bool(msg.is_extended_id)))

    def _reader_error(self, exc: BaseException) -> None:
        self._n_reader_errors += 1
        self._errors.append(f"{type(exc).__name__}: {exc}")
        _log.warning("CAN reader error: %r", exc)

    # -- used by subscribers / publishers (simulation thread) ------------------------------
    @property
    def replaying(self) -> bool:
        return self._replay is not None

    def subscribe(self, frame_id: int, extended: bool = False) -> queue.SimpleQueue:
        """Register an inbox for ``frame_id`` (11-bit unless ``extended``) before the simulation
        starts."""
        box: queue.SimpleQueue = queue.SimpleQueue()
        self._inboxes.setdefault((int(frame_id), bool(extended)), []).append(box)
        return box

    def watch_arrivals(self, frame_ids, extended: bool = False, cond=None):
        """An :class:`~evloc_drake.bridge.clock.ArrivalWatch` the reader thread signals on every frame
        of ``frame_ids`` (the on-arrival station loop waits on it; a replay needs none). ``cond``: a
        ``threading.Condition`` shared with other stations' watches."""
        from evloc_drake.bridge.clock import ArrivalWatch
        keys = [(int(i), bool(extended)) for i in frame_ids]
        w = ArrivalWatch(keys, cond)
        for k in keys:      # copy on write: the reader thread iterates these lists without a lock
            self._watches[k] = [*self._watches.get(k, ()), w]
        return w

    def unwatch(self, watch) -> None:
        """Stop signalling ``watch`` (:meth:`watch_arrivals`)."""
        for k in watch.keys:
            rest = [w for w in self._watches.get(k, ()) if w is not watch]
            if rest:
                self._watches[k] = rest
            else:
                self._watches.pop(k, None)

    def wait_frame(self, frame_id: int, timeout: float, extended: bool = False) -> can.Message | None:
        """The first frame with ``frame_id`` the reader receives within ``timeout`` s of wall clock,
        or None (live bus only: before the simulation starts; the subscribers see it too)."""
        if self._replay is not None:
            return None
        key = (int(frame_id), bool(extended))
        box: queue.SimpleQueue = queue.SimpleQueue()
        self._inboxes.setdefault(key, []).append(box)
        try:
            return box.get(timeout=max(float(timeout), 0.0))
        except queue.Empty:
            return None
        finally:
            self._inboxes[key].remove(box)
            if not self._inboxes[key]:
                del self._inboxes[key]

    def take(self, box: queue.SimpleQueue, frame_id: int, t: float, extended: bool = False) -> list:
        """Frames for ``frame_id`` consumed at simulated time ``t`` (recorded when recording)."""
        if self._replay is not None:
            return self._replay.take(((int(frame_id), bool(extended)),), t)
        out = drain(box)
        if out and self._index is not None:
            self._index.take(out, t)
        return out

    def send(self, msg: can.Message, t: float) -> bool:
        """Send a frame (counted; a bus error is counted and kept, never raised)."""
        if self._index is not None:
            with self._index.lock:
                self._log(msg, False, time.time())
        if self.bus is None:      # replay: outputs go nowhere
            self._n_tx += 1
            return True
        try:
            self.bus.send(msg, timeout=0.01)
            self._n_tx += 1
            return True
        except (can.CanError, OSError, ValueError) as exc:
            self._n_tx_errors += 1
            self._errors.append(f"send {type(exc).__name__}: {exc}")
            return False

    def _log(self, msg: can.Message, is_rx: bool, stamp) -> float:
        """Write one frame to the recording, stamped ``stamp`` (wall clock: the receive time python-can
        gave it, or the send time), never before the log's start. Returns the stamp used."""
        stamp = float(stamp) if stamp and math.isfinite(stamp) and stamp > 0 else time.time()
        stamp = max(stamp, self._t0)
        writer = self._writer
        if writer is None:          # closed: a reader outliving the interface logs nothing
            return stamp
        if msg.is_error_frame:
            out = can.Message(timestamp=stamp, is_error_frame=True, is_rx=is_rx)
        else:
            out = can.Message(timestamp=stamp, arbitration_id=msg.arbitration_id,
                              is_extended_id=msg.is_extended_id, data=bytes(msg.data),
                              dlc=msg.dlc if msg.is_remote_frame else len(msg.data),
                              is_remote_frame=msg.is_remote_frame, is_rx=is_rx)
        writer.on_message_received(out)
        return stamp

    # -- the periodic poll ----------------------------------------------------------------
    def _poll(self, context, state):
        t = context.get_time()
        x = LinkState(context.get_discrete_state(self._xi).get_value().copy())
        if self._replay is not None:
            ids = self._replay.keys_until(t)
            n_rx, n_unknown = len(ids), sum(1 for i in ids if i not in self._inboxes)
        else:
            n_rx, n_unknown = self._n_rx, self._n_unknown
            unclaimed = drain(self._unclaimed)
            if self._index is not None:
                self._index.forget(unclaimed)
                self._index.count(t, upto=int(n_rx))
        if n_rx > x.rx_frames:
            x.t_last_rx = t
        x.rx_frames, x.unknown_id = n_rx, n_unknown
        x.reader_errors = self._n_reader_errors
        silent = (t - x.t_last_rx) > self.watchdog_timeout
        if silent and x.silent == 0:
            x.silences += 1
        x.silent = 1.0 if silent else 0.0
        x.tx_frames, x.tx_errors, x.error_frames = self._n_tx, self._n_tx_errors, self._n_error_frames
        state.get_mutable_discrete_state(self._xi).set_value(x[:])
        errs = FrozenTuple(self._errors)
        state.get_mutable_abstract_state(int(self._ai)).set_value(errs)
        return EventStatus.Succeeded()

    def _calc_status(self, context, output):
        x = LinkState(context.get_discrete_state(self._xi).get_value().copy())
        x.t_last_rx = context.get_time() - x.t_last_rx      # -> silence_s
        output.SetFromVector(x[:])

    def _calc_watchdog(self, context, output):
        output.SetFromVector([LinkState(context.get_discrete_state(self._xi).get_value()).silent])

    def _calc_errors(self, context, output):
        output.set_value(context.get_abstract_state(int(self._ai)).get_value())

    def __enter__(self) -> "CanInterface":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the reader thread, shut the bus down and close the recording (idempotent)."""
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        if self.bus is not None and self._shared_bus:
            self.bus = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:  # shutting down a dead remote bus must not mask results
                _log.debug("bus shutdown: %r", exc)
            self.bus = None
        if self._writer is not None:
            with self._index.lock:
                self._writer.stop()
                self._writer = None
            self._index.save(index_path(self._record_path))


ALIGN_TOL = 5e-5
"""Largest difference [s] between a frame's stamp in the log and in its replay index (ASC keeps 1 us,
BLF 10 us); frames of one id are milliseconds apart."""


def _key_text(msg: can.Message) -> str:
    return f"{msg.arbitration_id:X}{'x' if msg.is_extended_id else ''}"


def _can_replay(path) -> TimedQueues:
    """Received frames of a recording, by (arbitration id, extended); markers and error frames left
    out. ``.asc`` goes through :func:`read_asc` (bad lines dropped and counted in ``drops``).

    With the recording's replay index (``can.asc.polls.npz``, :class:`~evloc_drake.bridge._replay.
    RecordIndex`) each frame is handed out at the poll that took it live and counted at the poll that
    counted it, so the replay is exact although the log's stamps are receive times. Without one (a log
    from elsewhere) the log's stamps are taken as the poll times."""
    if str(path).lower().endswith(".asc"):
        msgs, drops = read_asc(path)
    else:
        msgs, drops = list(can.LogReader(str(path))), {}
    rx = [m for m in msgs if m.is_rx and m.arbitration_id != LOG_MARKER_ID and not m.is_error_frame]
    index = load_index(path)
    drops = dict(drops)
    if index is None:
        q = TimedQueues((m.timestamp, (m.arbitration_id, bool(m.is_extended_id)), m) for m in rx)
    else:
        # stamps relative to the marker (ASC writes them so; BLF and others read back absolute)
        t0 = next((m.timestamp for m in msgs if m.arbitration_id == LOG_MARKER_ID and not m.is_rx), 0.0)
        paired, missing = align([(_key_text(m), m.timestamp - t0, m) for m in rx], index, ALIGN_TOL)
        key = lambda m: (m.arbitration_id, bool(m.is_extended_id))     # noqa: E731
        q = TimedQueues([(taken, key(m), m) for _, taken, _, m in paired if math.isfinite(taken)],
                        counted=[(c, key(m)) for c, _, _, m in paired if math.isfinite(c)])
        if missing:
            drops["not_in_log"] = missing
    q.drops = drops
    return q


_ASC_SKIP = re.compile(r"^\s*(date|base|internal|no internal|begin|end|//|$)", re.I)
_HEX = re.compile(r"^[0-9A-Fa-f]{1,2}$")


def read_asc(path) -> tuple[list, dict]:
    """CAN frames of a Vector ASCII log (the format ``can.Logger("x.asc")`` writes), line by line.

    A line that cannot be read is dropped and counted by reason instead of aborting the file
    (python-can's ASCReader raises ValueError on one bad hex byte and skips lines with an
    unparsable time silently): ``bad_time``, ``bad_id``, ``bad_dlc``, ``bad_data``,
    ``not_a_frame``. Header lines (date, base, Begin/End Triggerblock, comments) are not counted.
    Returns ``(messages, drops)``; stamps are relative to the file's start as python-can reads them.
    """
    with open(path, "rb") as f:
        return parse_asc_lines(f)


def parse_asc_lines(lines) -> tuple[list, dict]:
    """:func:`read_asc` on an iterable of lines (bytes or str)."""
    drops: collections.Counter = collections.Counter()
    out = []
    for raw in lines:
        line = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw).strip()
        if _ASC_SKIP.match(line):
            continue
        tok = line.split()
        try:
            t = float(tok[0])
            if not math.isfinite(t):
                raise ValueError
        except ValueError:
            drops["bad_time"] += 1
            continue
        if len(tok) >= 2 and tok[1].lower() == "start":       # "Start of measurement"
            continue
        if len(tok) < 3 or tok[2].lower() in ("errorframe",) or tok[1].lower() == "statistic:":
            if len(tok) >= 3 and tok[2].lower() == "errorframe":
                out.append(can.Message(timestamp=t, is_error_frame=True, is_rx=True))
            else:
                drops["not_a_frame"] += 1
            continue
        ident = tok[2]
        ext = ident.lower().endswith("x")
        try:
            arb = int(ident[:-1] if ext else ident, 16)
            if arb < 0 or arb > (0x1FFFFFFF if ext else 0x7FF):
                raise ValueError
        except ValueError:
            drops["bad_id"] += 1
            continue
        rest = [w.lower() for w in tok[3:]]
        if len(rest) < 2 or rest[0] not in ("rx", "tx"):
            drops["not_a_frame"] += 1
            continue
        is_rx = rest[0] == "rx"
        kind = rest[1]
        if kind == "r":
            try:
                dlc = int(rest[2], 16) if len(rest) > 2 else 0
            except ValueError:
                drops["bad_dlc"] += 1
                continue
            out.append(can.Message(timestamp=t, arbitration_id=arb, is_extended_id=ext,
                                   is_remote_frame=True, dlc=min(dlc, 8), is_rx=is_rx))
            continue
        if kind != "d" or len(rest) < 3:
            drops["not_a_frame"] += 1
            continue
        try:
            dlc = int(rest[2], 16)
            if not 0 <= dlc <= 8:
                raise ValueError
        except ValueError:
            drops["bad_dlc"] += 1
            continue
        hexes = rest[3:3 + dlc]
        if len(hexes) != dlc or not all(_HEX.match(h) for h in hexes):
            drops["bad_data"] += 1
            continue
        out.append(can.Message(timestamp=t, arbitration_id=arb, is_extended_id=ext,
                               data=bytes(int(h, 16) for h in hexes), is_rx=is_rx))
    return out, dict(drops)


def _keep(context, state) -> None:
    """Copy the context's state into the update buffer before DidNothing (LcmSubscriberSystem
    does the same: a simultaneous successful event must not apply stale buffer contents)."""
    state.get_mutable_discrete_state().SetFrom(context.get_discrete_state())
    state.get_mutable_abstract_state().SetFrom(context.get_abstract_state())


def stamp_diff(new: float, old: float, modulo: int = STAMP_MODULO) -> float:
    """Forward difference of a wrapping stamp, in (-modulo/2, modulo/2]."""
    d = (new - old) % modulo
    return d - modulo if d > modulo / 2 else d


def check_frame(message, ranges, msg: can.Message, x: SubState, stamp_signal: str | None,
                restart_gap: float, resync_after: int = RESYNC_AFTER) -> dict | None:
    """The decoded signals of ``msg``, or None after counting in ``x`` why it was refused.

    ``ranges``: ``(name, min, max)`` of every signal (the DBC's); ``x`` is the subscriber's
    :data:`SubState` (counters and stamp tracker, updated in place); ``restart_gap`` in stamp
    units. Refused: remote (RTR) frames, a DLC other than the DBC's, undecodable data, a
    non-finite or out-of-range signal, a repeated stamp, a stamp up to ``restart_gap`` behind the
    last one. ``resync_after`` such frames in a row, each a forward step of the one before, are
    taken as the sender's true clock (counted in ``resyncs``): a single corrupted stamp must not
    lock out the frames after it. A larger backward jump is a sender restart (counted, accepted)."""
    if msg.is_remote_frame:
        x.remote_frame += 1
        return None
    if len(msg.data) != message.length:
        x.wrong_dlc += 1
        return None
    try:
        d = message.decode(bytes(msg.data), decode_choices=False)
    except Exception:
        x.decode_error += 1
        return None
    for name, lo, hi in ranges:
        v = d[name]
        if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            x.out_of_range += 1
            return None
    if stamp_signal is not None:
        s = d[stamp_signal]
        if x.has_stamp:
            diff = stamp_diff(s, x.last_stamp)
            if diff == 0:
                x.duplicate += 1
                return None
            if diff < 0:
                if -diff <= restart_gap:
                    step = stamp_diff(s, x.ooo_stamp)
                    x.ooo_run = x.ooo_run + 1 if (x.ooo_run > 0 and 0 < step <= restart_gap) else 1
                    x.ooo_stamp = s
                    if x.ooo_run < resync_after:
                        x.out_of_order += 1
                        return None
                    x.resyncs += 1
                else:
                    x.restarts += 1          # restart: re-sync
            elif diff > restart_gap:
                x.gaps += 1
        x.last_stamp, x.has_stamp, x.ooo_run = s, 1.0, 0.0
    return d


class CanSubscriber(LeafSystem):
    """Decodes one DBC message into a vector.

    Ports: ``value`` (the chosen signals of the last accepted frame, physical units), ``status``
    (:data:`SUB_STATUS`: accepted count, age of the last frame [s], rejections by reason,
    sender stamp of the last frame) and the abstract ``message`` (dict of the last frame).

    Rejected frames never change ``value`` (:func:`check_frame` lists the reasons). Only 11-bit
    frames are taken unless ``extended``. The inbox is drained every ``period`` (default: the
    interface's poll period; a slow status frame can use a longer one).
    """

    def __init__(self, iface: CanInterface, message_name: str, *, robot_id: int = 0,
                 signals: Sequence[str] | None = None, stamp_signal: str | None = "T_MS",
                 stamp_scale: float = 0.001, restart_gap: float = RESTART_GAP_S,
                 initial: Sequence[float] | None = None, extended: bool = False,
                 period: float | None = None):
        super().__init__()
        self._iface = iface
        self.message = iface.dbc.get_message_by_name(message_name)
        self.frame_id = self.message.frame_id + check_robot_id(robot_id, iface.dbc)
        self.extended = bool(extended)
        names = [s.name for s in self.message.signals]
        if stamp_signal not in names:
            stamp_signal = None
        self._stamp = stamp_signal
        self._stamp_scale = stamp_scale
        self._restart_gap = restart_gap / stamp_scale
        self.signals = list(signals) if signals is not None else [n for n in names if n != stamp_signal]
        for s in self.signals:
            if s not in names:
                raise ValueError(f"{message_name} has no signal {s!r}; it has {names}")
        self._ranges = [(s.name, s.minimum, s.maximum) for s in self.message.signals]
        n = len(self.signals)
        self._n_head = len(SubState.get_fields())
        x0 = np.zeros(self._n_head + n)
        SubState(x0[:self._n_head]).t_last = -math.inf
        if initial is not None:
            x0[self._n_head:] = initial
        self._xi = self.DeclareDiscreteState(x0)
        self._ai = self.DeclareAbstractState(Value[object](FrozenDict()))
        self._box = iface.subscribe(self.frame_id, self.extended)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period or iface.poll_period,
                                                    0.0 if period else iface.poll_offset,
                                                    timed("read", self._update))
        self.DeclareVectorOutputPort("value", n, self._calc_value,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("status", len(SUB_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})
        self.DeclareAbstractOutputPort("message", lambda: Value[object]({}), self._calc_message,
                                       prerequisites_of_calc={self.abstract_state_ticket(self._ai)})

    def _update(self, context, state):
        t = context.get_time()
        frames = self._iface.take(self._box, self.frame_id, t, self.extended)
        if not frames:
            _keep(context, state)
            return EventStatus.DidNothing()
        xv = context.get_discrete_state(self._xi).get_value().copy()
        x = SubState(xv[:self._n_head])
        last = None
        for msg in frames:
            d = check_frame(self.message, self._ranges, msg, x, self._stamp, self._restart_gap)
            if d is not None:
                last = d
                x.count += 1
                x.t_last = t
        xv[:self._n_head] = x[:]
        if last is not None:
            xv[self._n_head:] = [last[s] for s in self.signals]
            state.get_mutable_abstract_state(int(self._ai)).set_value(FrozenDict(last, _t=t))
        else:
            state.get_mutable_abstract_state(int(self._ai)).set_value(
                context.get_abstract_state(int(self._ai)).get_value())
        state.get_mutable_discrete_state(self._xi).set_value(xv)
        return EventStatus.Succeeded()

    def _calc_value(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._xi).get_value()[self._n_head:])

    def _calc_status(self, context, output):
        # SubState starts with count, t_last, the counters, last_stamp: SUB_STATUS with t_last
        x = context.get_discrete_state(self._xi).get_value()
        st = x[:len(SUB_STATUS)].copy()
        st[1] = context.get_time() - st[1] if st[0] > 0 else math.inf
        output.SetFromVector(st)

    def _calc_message(self, context, output):
        output.set_value(context.get_abstract_state(int(self._ai)).get_value())


class CanPublisher(LeafSystem):
    """Encodes the input ``value`` into one DBC message and sends it.

    ``trigger``: ``"periodic"`` (every ``period``), ``"per_step"`` (every simulator step),
    ``"on_change"`` (checked every ``period``, sent when the value changed) or ``"forced"``.
    The stamp signal (``T_MS``) is filled with the simulated time in ms modulo 65536, and
    ``constants`` fills the signals not on the input; ``transform`` (with ``input_size``) maps the
    input vector to the signal values first. Values outside the DBC range are clipped
    and counted (``stats()['clipped']``); a non-finite input skips the frame (``'invalid'``).
    """

    def __init__(self, iface: CanInterface, message_name: str, *, robot_id: int = 0,
                 signals: Sequence[str] | None = None, trigger: str = "periodic",
                 period: float = TS, offset: float = 0.0, constants: dict | None = None,
                 stamp_signal: str | None = "T_MS", counter_signal: str | None = None,
                 transform=None, input_size: int | None = None):
        super().__init__()
        self._iface = iface
        self.message = iface.dbc.get_message_by_name(message_name)
        self.frame_id = self.message.frame_id + check_robot_id(robot_id, iface.dbc)
        names = [s.name for s in self.message.signals]
        self._stamp = stamp_signal if stamp_signal in names else None
        self._counter = counter_signal if counter_signal in names else None
        self._constants = dict(constants or {})
        skip = {self._stamp, self._counter, *self._constants}
        self.signals = list(signals) if signals is not None else [n for n in names if n not in skip]
        self._lims = {s.name: (s.minimum, s.maximum) for s in self.message.signals}
        self._transform = transform
        self._in = self.DeclareVectorInputPort("value", input_size or len(self.signals))
        self._last = None
        self._seq = 0
        self.counts = {"sent": 0, "clipped": 0, "invalid": 0, "send_errors": 0}
        pub = timed("write", self._publish)
        if trigger == "periodic":
            self.DeclarePeriodicPublishEvent(period, offset, pub)
        elif trigger == "per_step":
            self.DeclarePerStepPublishEvent(pub)
        elif trigger == "on_change":
            self.DeclarePeriodicPublishEvent(period, offset, timed("write", self._publish_on_change))
            self.DeclareInitializationPublishEvent(self._reset)
        elif trigger == "forced":
            self.DeclareForcedPublishEvent(pub)
        else:
            raise ValueError(f"trigger {trigger!r}: use periodic, per_step, on_change or forced")

    def stats(self) -> dict:
        return dict(self.counts)

    def _reset(self, context):
        self._last = None
        return EventStatus.Succeeded()

    def encode(self, values: Iterable[float], t: float) -> can.Message | None:
        """The frame for ``values`` at time ``t`` (None when a value is not finite)."""
        d = dict(self._constants)
        for name, v in zip(self.signals, values):
            v = float(v)
            if not math.isfinite(v):
                self.counts["invalid"] += 1
                return None
            lo, hi = self._lims[name]
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                self.counts["clipped"] += 1
                v = min(max(v, lo), hi)
            d[name] = v
        if self._stamp is not None:
            d[self._stamp] = int(round(t * 1000.0)) % STAMP_MODULO
        if self._counter is not None:
            d[self._counter] = self._seq % 256
        data = self.message.encode(d, scaling=True, strict=False)
        self._seq += 1
        return can.Message(arbitration_id=self.frame_id, is_extended_id=False, data=data,
                           timestamp=t)

    def _send(self, context, values):
        t = context.get_time()
        msg = self.encode(values, t)
        if msg is None:
            return EventStatus.DidNothing()
        if self._iface.send(msg, t):
            self.counts["sent"] += 1
        else:
            self.counts["send_errors"] += 1
        return EventStatus.Succeeded()

    def _value(self, context):
        v = self._in.Eval(context)
        return self._transform(v) if self._transform is not None else v

    def _publish(self, context):
        return self._send(context, self._value(context))

    def _publish_on_change(self, context):
        v = np.array(self._value(context))
        if self._last is not None and np.array_equal(v, self._last):
            return EventStatus.DidNothing()
        self._last = v
        return self._send(context, v)
