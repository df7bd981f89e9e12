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
  (DLC, decode, signal ranges from the DBC, duplicated / out-of-order sender stamps, restarts)
  and keeps the last accepted signals in state. Each rejection is counted by reason.
* :class:`CanPublisher` encodes an input vector into a frame, periodically, per step or on change.

Every frame a subscriber takes is stamped with the simulation time of the poll that consumed it.
With ``record=`` those stamps go to a python-can log (``.asc``, ``.blf``, ...); an interface
built with ``replay=`` hands out the same frames at the same polls, so a replay reproduces the live
estimates exactly (no thread, no wall clock involved).

Frame ids: the DBC holds the base ids of robot 0; robot k uses ``base + k`` (``hil/nxt.dbc``).
"""
from __future__ import annotations

import collections
import logging
import math
import os
import queue
import threading
import time
from pathlib import Path
from typing import Iterable, Sequence

import can
import cantools
import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from evloc_drake.bridge.clock import timed
from evloc_drake.models import differential as _diff
from evloc_drake.models import sensors as _sensors
from evloc_drake.bridge._replay import TimedQueues, drain
from evloc_drake.models.params import TS, DifferentialParams
from evloc_drake.systems.link import REPLY_FIELDS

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

#: CanInterface ``status`` vector layout.
LINK_STATUS = ("rx_frames", "unknown_id", "reader_errors", "silent", "silence_s",
               "silences", "tx_frames", "tx_errors", "error_frames")
#: CanSubscriber ``status`` vector layout.
SUB_STATUS = ("count", "age", "wrong_dlc", "out_of_range", "out_of_order", "duplicate",
              "restarts", "decode_error", "gaps", "last_stamp")
_SUB_COUNTERS = SUB_STATUS[2:9]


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
                 watchdog_timeout: float = 0.3, record: str | os.PathLike | None = None,
                 replay: str | os.PathLike | None = None, keep_errors: int = 100, **bus_kwargs):
        super().__init__()
        self.dbc = load_dbc(dbc)
        self.poll_period = float(poll_period)
        self.watchdog_timeout = float(watchdog_timeout)
        self._inboxes: dict[int, list[queue.SimpleQueue]] = {}
        self._unclaimed: queue.SimpleQueue = queue.SimpleQueue()
        self._errors: collections.deque = collections.deque(maxlen=keep_errors)
        self._n_rx = 0
        self._n_unknown = 0
        self._n_reader_errors = 0
        self._n_error_frames = 0
        self._n_tx = 0
        self._n_tx_errors = 0
        self._lock = threading.Lock()
        self._writer = None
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
            self._writer = can.Logger(str(record))
            self._writer.on_message_received(can.Message(
                timestamp=0.0, arbitration_id=LOG_MARKER_ID, is_extended_id=False, is_rx=False,
                data=b"EVLOC\x00\x00\x00"))
        # discrete: [rx, unknown, reader_errors, silent, t_last_rx, silences, tx, tx_err, err_frames]
        self._xi = self.DeclareDiscreteState(np.array([0, 0, 0, 0, 0.0, 0, 0, 0, 0], float))
        self._ai = self.DeclareAbstractState(Value[object](()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.poll_period, 0.0,
                                                    timed("read", self._poll))
        self.DeclareVectorOutputPort("status", len(LINK_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareVectorOutputPort("watchdog", 1, self._calc_watchdog,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareAbstractOutputPort("errors", lambda: Value[object](()), self._calc_errors,
                                       prerequisites_of_calc={self.all_state_ticket()})
        if self.bus is not None:
            self._notifier = can.Notifier(self.bus, [_Reader(self)], timeout=0.1)

    # -- reader thread side ---------------------------------------------------------------
    def _dispatch(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._n_error_frames += 1
            return
        self._n_rx += 1
        boxes = self._inboxes.get(msg.arbitration_id)
        if boxes is None:
            self._n_unknown += 1
            self._unclaimed.put(msg)
            return
        for box in boxes:
            box.put(msg)

    def _reader_error(self, exc: BaseException) -> None:
        self._n_reader_errors += 1
        self._errors.append(f"{type(exc).__name__}: {exc}")
        _log.warning("CAN reader error: %r", exc)

    # -- used by subscribers / publishers (simulation thread) ------------------------------
    @property
    def replaying(self) -> bool:
        return self._replay is not None

    def subscribe(self, frame_id: int) -> queue.SimpleQueue:
        """Register an inbox for ``frame_id`` (before the simulation starts)."""
        box: queue.SimpleQueue = queue.SimpleQueue()
        self._inboxes.setdefault(int(frame_id), []).append(box)
        return box

    def take(self, box: queue.SimpleQueue, frame_id: int, t: float) -> list:
        """Frames for ``frame_id`` consumed at simulated time ``t`` (recorded when recording)."""
        if self._replay is not None:
            return self._replay.take((frame_id,), t)
        out = drain(box)
        if out and self._writer is not None:
            for m in out:
                self._record(m, t, True)
        return out

    def send(self, msg: can.Message, t: float) -> bool:
        """Send a frame (counted; a bus error is counted and kept, never raised)."""
        if self._writer is not None:
            self._record(msg, t, False)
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

    def _record(self, msg: can.Message, t: float, is_rx: bool) -> None:
        self._writer.on_message_received(can.Message(
            timestamp=float(t), arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
            data=bytes(msg.data), dlc=len(msg.data), is_rx=is_rx))

    # -- the periodic poll ----------------------------------------------------------------
    def _poll(self, context, state):
        t = context.get_time()
        x = context.get_discrete_state(self._xi).get_value().copy()
        if self._replay is not None:
            ids = self._replay.keys_until(t)
            n_rx, n_unknown = len(ids), sum(1 for i in ids if i not in self._inboxes)
        else:
            n_rx, n_unknown = self._n_rx, self._n_unknown
            while True:
                try:
                    m = self._unclaimed.get_nowait()
                except queue.Empty:
                    break
                if self._writer is not None:
                    self._record(m, t, True)
        if n_rx > x[0]:
            x[4] = t
            if x[3] > 0:
                x[3] = 0.0
        x[0], x[1] = n_rx, n_unknown
        x[2] = self._n_reader_errors
        silent = (t - x[4]) > self.watchdog_timeout
        if silent and x[3] == 0:
            x[5] += 1
        x[3] = 1.0 if silent else 0.0
        x[6], x[7], x[8] = self._n_tx, self._n_tx_errors, self._n_error_frames
        state.get_mutable_discrete_state(self._xi).set_value(x)
        errs = tuple(self._errors)
        state.get_mutable_abstract_state(int(self._ai)).set_value(errs)
        return EventStatus.Succeeded()

    def _calc_status(self, context, output):
        x = context.get_discrete_state(self._xi).get_value().copy()
        x[4] = context.get_time() - x[4]
        output.SetFromVector(x)

    def _calc_watchdog(self, context, output):
        x = context.get_discrete_state(self._xi).get_value()
        output.SetFromVector([x[3]])

    def _calc_errors(self, context, output):
        output.set_value(context.get_abstract_state(int(self._ai)).get_value())

    def close(self) -> None:
        """Stop the reader thread, shut the bus down and close the recording."""
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:  # shutting down a dead remote bus must not mask results
                _log.debug("bus shutdown: %r", exc)
            self.bus = None
        if self._writer is not None:
            self._writer.stop()
            self._writer = None


def _can_replay(path) -> TimedQueues:
    """Received frames of a recording, by arbitration id (markers and error frames left out)."""
    return TimedQueues((m.timestamp, m.arbitration_id, m) for m in can.LogReader(str(path))
                       if m.is_rx and m.arbitration_id != LOG_MARKER_ID and not m.is_error_frame)


def _keep(context, state) -> None:
    """Copy the context's state into the update buffer before DidNothing (LcmSubscriberSystem
    does the same: a simultaneous successful event must not apply stale buffer contents)."""
    state.get_mutable_discrete_state().SetFrom(context.get_discrete_state())
    state.get_mutable_abstract_state().SetFrom(context.get_abstract_state())


def _stamp_diff(new: float, old: float, modulo: int) -> float:
    """Forward difference of a wrapping stamp, in (-modulo/2, modulo/2]."""
    d = (new - old) % modulo
    return d - modulo if d > modulo / 2 else d


class CanSubscriber(LeafSystem):
    """Decodes one DBC message into a vector.

    Ports: ``value`` (the chosen signals of the last accepted frame, physical units), ``status``
    (:data:`SUB_STATUS`: accepted count, age of the last frame [s], rejections by reason,
    sender stamp of the last frame) and the abstract ``message`` (dict of the last frame).

    Rejected frames never change ``value``: wrong DLC, undecodable, any signal outside the DBC
    [min|max], a duplicated or out-of-order sender stamp (``stamp_signal``, default ``T_MS``).
    A backward stamp jump of more than ``restart_gap`` seconds is a sender restart: counted and
    accepted (the stamp tracker re-syncs). A forward jump of more than that is a gap.
    """

    def __init__(self, iface: CanInterface, message_name: str, *, robot_id: int = 0,
                 signals: Sequence[str] | None = None, stamp_signal: str | None = "T_MS",
                 stamp_scale: float = 0.001, restart_gap: float = RESTART_GAP_S,
                 initial: Sequence[float] | None = None):
        super().__init__()
        self._iface = iface
        self.message = iface.dbc.get_message_by_name(message_name)
        self.frame_id = self.message.frame_id + int(robot_id)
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
        # discrete layout: [count, t_last, counters(7), last_stamp, has_stamp, values(n)]
        self._layout_values = 2 + len(_SUB_COUNTERS) + 2
        x0 = np.zeros(self._layout_values + n)
        x0[1] = -math.inf
        if initial is not None:
            x0[self._layout_values:] = initial
        self._xi = self.DeclareDiscreteState(x0)
        self._ai = self.DeclareAbstractState(Value[object]({}))
        self._box = iface.subscribe(self.frame_id)
        self.DeclarePeriodicUnrestrictedUpdateEvent(iface.poll_period, 0.0,
                                                    timed("read", self._update))
        self.DeclareVectorOutputPort("value", n, self._calc_value,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("status", len(SUB_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})
        self.DeclareAbstractOutputPort("message", lambda: Value[object]({}), self._calc_message,
                                       prerequisites_of_calc={self.abstract_state_ticket(self._ai)})

    def _check(self, msg, x) -> dict | None:
        """The decoded frame, or None after counting why it was rejected."""
        c0 = 2
        if len(msg.data) != self.message.length:
            x[c0 + 0] += 1
            return None
        try:
            d = self.message.decode(bytes(msg.data), decode_choices=False)
        except Exception:
            x[c0 + 5] += 1
            return None
        for name, lo, hi in self._ranges:
            v = d[name]
            if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
                x[c0 + 1] += 1
                return None
        if self._stamp is not None:
            s = d[self._stamp]
            i_last, i_has = c0 + 7, c0 + 8
            if x[i_has]:
                diff = _stamp_diff(s, x[i_last], STAMP_MODULO)
                if diff == 0:
                    x[c0 + 3] += 1
                    return None
                if diff < 0:
                    if -diff <= self._restart_gap:
                        x[c0 + 2] += 1
                        return None
                    x[c0 + 4] += 1   # restart: re-sync
                elif diff > self._restart_gap:
                    x[c0 + 6] += 1
            x[i_last], x[i_has] = s, 1.0
        return d

    def _update(self, context, state):
        t = context.get_time()
        frames = self._iface.take(self._box, self.frame_id, t)
        if not frames:
            _keep(context, state)
            return EventStatus.DidNothing()
        x = context.get_discrete_state(self._xi).get_value().copy()
        last = None
        for msg in frames:
            d = self._check(msg, x)
            if d is not None:
                last = d
                x[0] += 1
                x[1] = t
        if last is not None:
            x[self._layout_values:] = [last[s] for s in self.signals]
            state.get_mutable_abstract_state(int(self._ai)).set_value(dict(last, _t=t))
        else:
            state.get_mutable_abstract_state(int(self._ai)).set_value(
                context.get_abstract_state(int(self._ai)).get_value())
        state.get_mutable_discrete_state(self._xi).set_value(x)
        return EventStatus.Succeeded()

    def _calc_value(self, context, output):
        output.SetFromVector(context.get_discrete_state(self._xi).get_value()[self._layout_values:])

    def _calc_status(self, context, output):
        x = context.get_discrete_state(self._xi).get_value()
        age = context.get_time() - x[1] if x[0] > 0 else math.inf
        output.SetFromVector(np.concatenate([[x[0], age], x[2:2 + len(_SUB_COUNTERS)], [x[9]]]))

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
        self.frame_id = self.message.frame_id + int(robot_id)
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


# ---------------------------------------------------------------------------------------------
# NXT-specific adapters: decoded frames <-> the core's ports (z_v, u, z_enc, global_reply)
# ---------------------------------------------------------------------------------------------

class NxtDifferentialSensors(LeafSystem):
    """The differential robot's sensor suite rebuilt from CAN: the same ports as the simulated one.

    Inputs: ``encoders`` [ENC_L, ENC_R] counts, ``gyro`` [RATE], ``compass`` [HEADING deg],
    ``accel_1`` / ``accel_2`` [AX] (over the left / right wheel) and the matching ``*_status``
    ports of the subscribers. It updates every ``period`` (default: ``Ts``; the station uses the
    bus poll period so a fresh frame reaches the filter without waiting a whole Ts) and outputs
    ``z_v`` = [v_enc, w_enc, w_gyr, w_comp],
    ``u`` = [a, alpha] (3.22) and ``z_enc`` = [v_L, v_R] (encoder preprocessing of L13201-13232:
    count difference over the sender's own stamps, then (3.13)). Without a fresh frame the last
    value is held. A sender restart resets the encoder and compass references.
    """

    def __init__(self, params: DifferentialParams | None = None, Ts: float = TS,
                 gyro_bias: float = 0.0, compass: _sensors.CompassConfig | None = None,
                 period: float | None = None):
        super().__init__()
        self._p = params or DifferentialParams()
        self._Ts = Ts
        self._gyro_bias = gyro_bias
        self._compass = compass or _sensors.CompassConfig()
        self._enc = self.DeclareVectorInputPort("encoders", 2)
        self._gyr = self.DeclareVectorInputPort("gyro", 1)
        self._cmp = self.DeclareVectorInputPort("compass", 1)
        self._a1 = self.DeclareVectorInputPort("accel_1", 1)
        self._a2 = self.DeclareVectorInputPort("accel_2", 1)
        self._enc_st = self.DeclareVectorInputPort("encoders_status", len(SUB_STATUS))
        self._cmp_st = self.DeclareVectorInputPort("compass_status", len(SUB_STATUS))
        # [z_v(4), u(2), z_enc(2), encL, encR, enc_stamp, enc_count, enc_restarts, heading,
        #  cmp_stamp, cmp_count, cmp_restarts]
        self._xi = self.DeclareDiscreteState(np.zeros(17))
        self.DeclarePeriodicDiscreteUpdateEvent(period or Ts, 0.0, timed("read", self._step))
        self.DeclareVectorOutputPort("z_v", 4, lambda c, o: o.SetFromVector(self._x(c)[0:4]),
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("u", 2, lambda c, o: o.SetFromVector(self._x(c)[4:6]),
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("z_enc", 2, lambda c, o: o.SetFromVector(self._x(c)[6:8]),
                                     prerequisites_of_calc={self.xd_ticket()})

    def _x(self, context):
        return context.get_discrete_state(self._xi).get_value()

    def _step(self, context, discrete_state):
        x = self._x(context).copy()
        st = self._enc_st.Eval(context)
        count, restarts, stamp = st[0], st[6], st[9]
        if count > x[11]:
            enc = self._enc.Eval(context)
            if x[11] == 0 or restarts != x[12]:
                v_L, v_R = x[6], x[7]   # first frame or sender restart: new reference, hold
            else:
                dt = (_stamp_diff(stamp, x[10], STAMP_MODULO) * 1e-3) or self._Ts
                v_L = _sensors.encoder_speed(enc[0] - x[8], self._p.wheel_radius, dt)
                v_R = _sensors.encoder_speed(enc[1] - x[9], self._p.wheel_radius, dt)
            x[8], x[9], x[10], x[11], x[12] = enc[0], enc[1], stamp, count, restarts
            x[6], x[7] = v_L, v_R
            x[0], x[1] = _diff.wheels_to_body(v_L, v_R, self._p.wheel_track)
        x[2] = self._gyr.Eval(context)[0] - self._gyro_bias
        cst = self._cmp_st.Eval(context)
        if cst[0] > x[15]:
            heading = self._cmp.Eval(context)[0]
            if x[15] == 0 or cst[6] != x[16]:
                w_comp = x[3]
            else:
                dt = (_stamp_diff(cst[9], x[14], STAMP_MODULO) * 1e-3) or self._Ts
                w_comp = _sensors.compass_rate(x[13], heading, dt, self._compass)
            x[13], x[14], x[15], x[16] = heading, cst[9], cst[0], cst[6]
            x[3] = w_comp
        a_L = self._a1.Eval(context)[0]
        a_R = self._a2.Eval(context)[0]
        x[4], x[5] = _diff.accel_two_particle(a_L, a_R, self._p.gamma, self._p.lam)
        discrete_state.get_mutable_vector(self._xi).SetFromVector(x)


#: The core's ``global_reply`` layout (``evloc_drake.systems.link.REPLY_FIELDS``).
GLOBAL_REPLY = REPLY_FIELDS


class CanGlobalPoseLink(LeafSystem):
    """Event-based global pose over CAN: the same ports as the simulated link.

    Input ``request`` (1 = want a correction): on a rising edge (and again every
    ``retry_period`` while it stays 1 and nothing came back) a GLOBAL_POSE_REQUEST with a new
    REQ_SEQ is sent. Inputs ``reply`` / ``reply_meta`` (+ their ``*_status``) come from two
    CanSubscribers of GLOBAL_POSE_REPLY and GLOBAL_POSE_REPLY_META. When both halves with the same
    REPLY_SEQ are in, ``global_reply`` (:data:`GLOBAL_REPLY`) gets a new ``seq``; ``T_ss`` is the
    round trip measured here, ``T_cam`` the responder's processing time. Optional input
    ``pose_velocity`` [x, y, theta, vx_W, vy_W] is sampled when a request goes out and fills
    ``x_ev, y_ev, vx_e, vy_e`` for the delay compensation (8.1)/(8.2). Streamed replies (no
    request outstanding) are delivered too when ``accept_unrequested``.
    """

    def __init__(self, iface: CanInterface, *, robot_id: int = 0, retry_period: float = 1.0,
                 accept_unrequested: bool = True, poll_period: float | None = None):
        super().__init__()
        self._iface = iface
        self._req = self.DeclareVectorInputPort("request", 1)
        self._pose = self.DeclareVectorInputPort("reply", 4)       # X, Y, THETA, REPLY_SEQ
        self._meta = self.DeclareVectorInputPort("reply_meta", 5)  # SEQ, N_SAT, T_CAM, SXY, STH
        self._pose_st = self.DeclareVectorInputPort("reply_status", len(SUB_STATUS))
        self._meta_st = self.DeclareVectorInputPort("reply_meta_status", len(SUB_STATUS))
        self._msg = iface.dbc.get_message_by_name("GLOBAL_POSE_REQUEST")
        self._frame_id = self._msg.frame_id + int(robot_id)
        self._retry = retry_period
        self._accept_unrequested = accept_unrequested
        self._pv = self.DeclareVectorInputPort("pose_velocity", 5)
        # [reply, req_seq, t_req, outstanding, last_req_input, pose_count, meta_count, sent, pv(5)]
        self._xi = self.DeclareDiscreteState(np.zeros(len(GLOBAL_REPLY) + 12))
        self.DeclarePeriodicDiscreteUpdateEvent(poll_period or iface.poll_period, 0.0,
                                                timed("read", self._step))
        self.DeclareVectorOutputPort(
            "global_reply", len(GLOBAL_REPLY),
            lambda c, o: o.SetFromVector(
                c.get_discrete_state(self._xi).get_value()[:len(GLOBAL_REPLY)]),
            prerequisites_of_calc={self.xd_ticket()})

    def _step(self, context, discrete_state):
        t = context.get_time()
        x = context.get_discrete_state(self._xi).get_value().copy()
        n = len(GLOBAL_REPLY)
        req = self._req.Eval(context)[0] > 0.5
        rising = req and x[n + 3] < 0.5
        if req and (rising or (x[n + 2] > 0 and t - x[n + 1] >= self._retry - 1e-9)):
            x[n] = (x[n] + 1) % 256
            x[n + 1] = t
            x[n + 2] = 1.0
            data = self._msg.encode({"REQ_SEQ": int(x[n]), "FLAGS": 0,
                                     "T_MS": int(round(t * 1000)) % STAMP_MODULO})
            self._iface.send(can.Message(arbitration_id=self._frame_id, is_extended_id=False,
                                         data=data), t)
            x[n + 6] += 1
            if self._pv.HasValue(context):
                x[n + 7:n + 12] = self._pv.Eval(context)
        x[n + 3] = 1.0 if req else 0.0
        pc, mc = self._pose_st.Eval(context)[0], self._meta_st.Eval(context)[0]
        if pc > x[n + 4] and mc > x[n + 5]:
            pose, meta = self._pose.Eval(context), self._meta.Eval(context)
            if int(pose[3]) == int(meta[0]):
                x[n + 4], x[n + 5] = pc, mc
                answered = x[n + 2] > 0 and int(pose[3]) == int(x[n])
                if answered or self._accept_unrequested:
                    T_ss = t - x[n + 1] if answered else 0.0
                    sxy, sth = meta[3], meta[4]
                    x[0] += 1
                    x[1:4] = pose[0:3]
                    x[4], x[5], x[6] = meta[2], T_ss, t
                    x[7] = x[8] = sxy * sxy
                    x[9] = sth * sth
                    x[10] = meta[1]
                    pv = x[n + 7:n + 12] if answered else np.zeros(5)
                    x[11:15] = pv[3], pv[4], pv[0], pv[1]
                    lag = meta[2] + 0.5 * (T_ss - meta[2]) if answered else meta[2]
                    x[15], x[16] = 1.0, t - lag      # valid, t_capture as in (8.1)
                    if answered:
                        x[n + 2] = 0.0
        discrete_state.get_mutable_vector(self._xi).SetFromVector(x)


def add_nxt_can_sources(builder, iface: CanInterface, *, robot_id: int = 0,
                        params: DifferentialParams | None = None, Ts: float = TS,
                        gyro_bias: float = 0.0, prefix: str = "") -> dict:
    """Add the subscribers and adapters of one differential NXT; returns the ports by name.

    Keys: ``z_v``, ``u``, ``z_enc`` (outputs), ``global_reply`` (output), ``request`` (input),
    ``watchdog``/``link_status`` (interface outputs) and the subscriber systems under ``subs``.
    """
    pre = prefix or f"robot{robot_id}_"
    subs = {}
    for name, sigs in (("ENCODERS", ["ENC_L", "ENC_R"]), ("GYRO", ["RATE"]),
                       ("COMPASS", ["HEADING"]), ("ACCEL_1", ["AX"]), ("ACCEL_2", ["AX"]),
                       ("GLOBAL_POSE_REPLY", ["X", "Y", "THETA", "REPLY_SEQ"]),
                       ("GLOBAL_POSE_REPLY_META", ["REPLY_SEQ", "N_SAT", "T_CAM", "SIGMA_XY",
                                                   "SIGMA_THETA"]),
                       ("NXT_HEARTBEAT", ["UPTIME_MS", "BOOT_COUNT", "STATE", "SEQ", "ERRORS"])):
        subs[name] = builder.AddNamedSystem(pre + "can_" + name.lower(),
                                            CanSubscriber(iface, name, robot_id=robot_id,
                                                          signals=sigs))
    sens = builder.AddNamedSystem(pre + "can_sensors",
                                  NxtDifferentialSensors(params, Ts, gyro_bias=gyro_bias,
                                                         period=iface.poll_period))
    for port, name in (("encoders", "ENCODERS"), ("gyro", "GYRO"), ("compass", "COMPASS"),
                       ("accel_1", "ACCEL_1"), ("accel_2", "ACCEL_2")):
        builder.Connect(subs[name].GetOutputPort("value"), sens.GetInputPort(port))
    builder.Connect(subs["ENCODERS"].GetOutputPort("status"), sens.GetInputPort("encoders_status"))
    builder.Connect(subs["COMPASS"].GetOutputPort("status"), sens.GetInputPort("compass_status"))
    link = builder.AddNamedSystem(pre + "can_global_link", CanGlobalPoseLink(iface, robot_id=robot_id))
    builder.Connect(subs["GLOBAL_POSE_REPLY"].GetOutputPort("value"), link.GetInputPort("reply"))
    builder.Connect(subs["GLOBAL_POSE_REPLY"].GetOutputPort("status"),
                    link.GetInputPort("reply_status"))
    builder.Connect(subs["GLOBAL_POSE_REPLY_META"].GetOutputPort("value"),
                    link.GetInputPort("reply_meta"))
    builder.Connect(subs["GLOBAL_POSE_REPLY_META"].GetOutputPort("status"),
                    link.GetInputPort("reply_meta_status"))
    return {"z_v": sens.GetOutputPort("z_v"), "u": sens.GetOutputPort("u"),
            "z_enc": sens.GetOutputPort("z_enc"), "global_reply": link.GetOutputPort("global_reply"),
            "request": link.GetInputPort("request"),
            "pose_velocity": link.GetInputPort("pose_velocity"), "sensors": sens, "link": link, "subs": subs}
