"""MAVLink bridge: Drake systems over a pymavlink network endpoint (no serial ports).

:class:`MavlinkInterface` owns one ``mavutil.mavlink_connection`` on ``udpin:``, ``udpout:``,
``tcp:`` or ``tcpin:`` and one reader thread that parses everything, sorts messages into
per-type inboxes and counts what is not a message (bad CRC, garbage bytes, unknown ids, gaps in
the senders' sequence numbers). Subscribers drain their inbox in a periodic unrestricted update,
exactly like the CAN bridge (:mod:`evloc_drake.bridge.can`), so the same record / exact replay
holds: a recording is a standard ``.tlog`` (8-byte big-endian microseconds since the epoch, then the
raw packet) of every message in and out, stamped when received or sent (so ``mavlogdump.py`` and
``mavutil.mavlink_connection("x.tlog")`` read it), and a replay index beside it
(``mavlink.tlog.polls.npz``: the poll that counted and the poll that took each received message).

GPS fixes (GPS_RAW_INT, GPS_INPUT, HIL_GPS) become the core's global measurement in the local
world frame W (x east, y north of a :class:`GeoDatum`, optionally rotated); the horizontal
accuracy, or HDOP times a user range error, gives R. The fix is published on ``global_reply``
with the ARCHITECTURE.md layout, so the N_sat gate and R scaling of the filters work unchanged.

Every fix passes a plausibility gate first (:func:`check_gps_fix`: fix type, finite fields,
field ranges of the MAVLink spec, altitude, accuracy, distance from the datum and, against the
time elapsed and the robot's maximum speed, from the last accepted fix); every refusal is counted
by reason on the subscriber's ``status``. Set-points with a non-finite used field are refused and
counted. ``UNKNOWN_<id>`` messages (ids this dialect does not know) count as ``unknown_msg``.
:func:`read_tlog` reads a tlog record by record and re-synchronises after damaged bytes.

Frames on the wire are MAVLink's: LOCAL_NED (x north, y east, z down, yaw clockwise from north).
W is x east, y north, theta counter-clockwise from east (the datum's ``yaw`` rotates it).

The interface is a context manager: ``with MavlinkInterface("udpin:127.0.0.1:14550") as mav:``.
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import queue
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from evloc_drake.bridge._layout import namedview  # noqa: E402
from pydrake.common.value import Value  # noqa: E402
from pydrake.systems.framework import EventStatus, LeafSystem  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from evloc_drake.bridge._replay import (FrozenTuple, RecordIndex, TimedQueues, align, drain,  # noqa: E402
                                        index_path, load_index)
from evloc_drake.bridge.clock import timed  # noqa: E402
from evloc_drake.models.params import TS  # noqa: E402
from evloc_drake.models.sensors import NO_HEADING_VAR  # noqa: E402
from evloc_drake.systems.link import REPLY_FIELDS  # noqa: E402

_log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

ALLOWED_SCHEMES = ("udpin:", "udpout:", "tcp:", "tcpin:")
GPS_TYPES = ("GPS_RAW_INT", "GPS_INPUT", "HIL_GPS")
RESTART_GAP_S = 2.0
RESYNC_AFTER = 3
"""Consecutive fixes refused as a jump, each consistent with the one before, after which the gate
takes them as the truth (the robot really was moved, or the first fix was the bad one)."""

#: MavlinkInterface ``status`` layout.
MAV_LINK_STATUS = ("rx_msgs", "bad_crc", "garbage_bytes", "unknown_msg", "seq_lost",
                   "reader_errors", "silent", "silence_s", "silences", "tx_msgs", "tx_errors")
#: MavlinkInterface discrete state (``status`` has ``silence_s`` where this has ``t_last_rx``).
MavLinkState = namedview("MavLinkState", tuple("t_last_rx" if f == "silence_s" else f
                                                for f in MAV_LINK_STATUS))
#: The core's ``global_reply`` layout (``evloc_drake.systems.link.REPLY_FIELDS``).
GLOBAL_REPLY = REPLY_FIELDS
#: MavlinkGpsSubscriber ``fix``: the last fix, valid or not, laid out like the simulated global
#: sensor's ``measurement`` (pose, validity, capture time, processing time, R diagonal, N_sat).
GPS_FIX = ("x", "y", "theta", "valid", "t_capture", "T_proc", "R_xx", "R_yy", "R_tt", "n_sat")
#: MavlinkGpsSubscriber ``status`` layout.
GPS_STATUS = ("count", "age", "delivered", "no_fix", "out_of_range", "duplicate", "out_of_order",
              "restarts", "not_requested", "fix_type", "hdop", "sigma_h", "has_heading",
              "bad_accuracy", "far_from_datum", "jump", "bad_yaw", "resyncs")
GpsStatus = namedview("GpsStatus", GPS_STATUS)
GpsFix = namedview("GpsFix", GPS_FIX)
GlobalReply = namedview("GlobalReply", REPLY_FIELDS)
_GpsTrack = namedview("GpsTrack", (
    "last_time_usec", "has_time", "req_prev", "t_req", "x_ev", "y_ev", "theta_ev", "vx_e", "vy_e",
    "last_x", "last_y", "last_t", "last_sigma", "has_last",
    "cand_x", "cand_y", "cand_t", "cand_sigma", "cand_run"))
#: MavlinkSetpointSubscriber ``setpoint`` layout.
SETPOINT = ("count", "age", "has_position", "x", "y", "has_velocity", "v", "w", "has_yaw",
            "theta", "rejected")
Setpoint = namedview("Setpoint", SETPOINT)
#: MavlinkSetpointSubscriber ``status`` layout (``rejected``: a frame or mask it cannot use).
SETPOINT_STATUS = ("count", "rejected", "non_finite", "other_target")
_SetpointState = namedview("SetpointState", SETPOINT + SETPOINT_STATUS[2:])


@dataclass(frozen=True)
class GpsLimits:
    """The GPS plausibility gate (:func:`check_gps_fix`).

    ``min_fix_type`` 2 (2D; a planar robot needs no altitude); ``max_hdop`` 10 and ``max_sigma``
    20 m: worse is "poor" in every receiver's classification and useless indoors or on a 10 m
    field; ``min_sigma`` 0.01 m: RTK's floor, below it the fix would be fused as R ~ 0;
    ``max_alt_offset`` 1000 m from the datum (a ground robot); ``max_datum_distance`` 5 km (the
    local tangent plane W stays flat to 2 mm there); ``max_speed`` [m/s] the robot's top speed and
    ``n_sigma`` the fixes' own noise allowance in the jump test."""
    min_fix_type: int = 2
    max_hdop: float = 10.0
    max_sigma: float = 20.0
    min_sigma: float = 0.01
    max_alt_offset: float = 1000.0
    max_datum_distance: float = 5000.0
    max_speed: float = 1.0
    n_sigma: float = 4.0


# ------------------------------------------------------------------------------------------
# geodesy: WGS-84 geodetic <-> local east/north/up tangent plane at a datum
# ------------------------------------------------------------------------------------------
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


@dataclass(frozen=True)
class GeoDatum:
    """Origin of the local frame W: latitude/longitude [deg], altitude [m], and the angle
    ``yaw`` [rad] of W's x axis counter-clockwise from east (0: x east, y north)."""
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0
    yaw: float = 0.0


def _ecef(lat, lon, alt):
    s, c = math.sin(lat), math.cos(lat)
    n = _A / math.sqrt(1.0 - _E2 * s * s)
    return np.array([(n + alt) * c * math.cos(lon), (n + alt) * c * math.sin(lon),
                     (n * (1.0 - _E2) + alt) * s])


def _enu_rotation(lat, lon):
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def geodetic_to_local(lat_deg, lon_deg, alt_m, datum: GeoDatum):
    """(x, y, z) of a WGS-84 point in W (exact ECEF -> ENU, then the datum's yaw)."""
    lat0, lon0 = math.radians(datum.lat_deg), math.radians(datum.lon_deg)
    d = _ecef(math.radians(lat_deg), math.radians(lon_deg), alt_m) - _ecef(lat0, lon0, datum.alt_m)
    e, n, u = _enu_rotation(lat0, lon0) @ d
    c, s = math.cos(datum.yaw), math.sin(datum.yaw)
    return c * e + s * n, -s * e + c * n, u


def local_to_geodetic(x, y, z, datum: GeoDatum):
    """Inverse of :func:`geodetic_to_local`: (lat_deg, lon_deg, alt_m)."""
    c, s = math.cos(datum.yaw), math.sin(datum.yaw)
    e, n = c * x - s * y, s * x + c * y
    lat0, lon0 = math.radians(datum.lat_deg), math.radians(datum.lon_deg)
    p = _ecef(lat0, lon0, datum.alt_m) + _enu_rotation(lat0, lon0).T @ np.array([e, n, z])
    lon = math.atan2(p[1], p[0])
    r = math.hypot(p[0], p[1])
    lat = math.atan2(p[2], r * (1.0 - _E2))
    for _ in range(6):
        sl = math.sin(lat)
        nn = _A / math.sqrt(1.0 - _E2 * sl * sl)
        lat = math.atan2(p[2] + _E2 * nn * sl, r)
    sl = math.sin(lat)
    nn = _A / math.sqrt(1.0 - _E2 * sl * sl)
    alt = r / math.cos(lat) - nn
    return math.degrees(lat), math.degrees(lon), alt


def yaw_ned_to_theta(yaw_ned: float, datum: GeoDatum) -> float:
    """MAVLink yaw (clockwise from north) -> theta in W (counter-clockwise from W's x)."""
    return math.atan2(math.sin(math.pi / 2 - yaw_ned - datum.yaw),
                      math.cos(math.pi / 2 - yaw_ned - datum.yaw))


def theta_to_yaw_ned(theta: float, datum: GeoDatum) -> float:
    y = math.pi / 2 - theta - datum.yaw
    return math.atan2(math.sin(y), math.cos(y))


def w_to_ned(x, y, datum: GeoDatum):
    """W (x, y) -> LOCAL_NED (north, east): rotate to east/north, then swap."""
    c, s = math.cos(datum.yaw), math.sin(datum.yaw)
    return s * x + c * y, c * x - s * y


def ned_to_w(north, east, datum: GeoDatum):
    c, s = math.cos(datum.yaw), math.sin(datum.yaw)
    return c * east + s * north, -s * east + c * north


def gps_measurement(msg, datum: GeoDatum, *, uere: float = 1.5, sigma_yaw: float = 0.05,
                    default_sigma: float = 10.0) -> dict:
    """A GPS_RAW_INT / GPS_INPUT / HIL_GPS message as a local measurement.

    Returns ``x, y, theta, has_heading, n_sat, fix_type, hdop, sigma_h, time_usec, lat, lon``.
    sigma_h is the reported horizontal accuracy when there is one, else HDOP x ``uere``, else
    ``default_sigma``. Heading comes from the optional ``yaw`` field (centidegrees, 0 = none), its
    sigma ``sigma_yaw`` from GPS_RAW_INT's ``hdg_acc`` when the receiver reports one, else the argument.
    """
    kind = msg.get_type()
    lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
    alt = msg.alt * (1.0 if kind == "GPS_INPUT" else 1e-3)
    hacc = None
    if kind == "GPS_INPUT":
        hdop = msg.hdop if not (msg.ignore_flags & mavlink.GPS_INPUT_IGNORE_FLAG_HDOP) else None
        if not (msg.ignore_flags & mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY) \
                and msg.horiz_accuracy > 0:
            hacc = float(msg.horiz_accuracy)
    else:
        hdop = None if msg.eph == 65535 else msg.eph / 100.0
        h_acc_mm = getattr(msg, "h_acc", 0) or 0
        if kind == "GPS_RAW_INT" and h_acc_mm > 0:
            hacc = h_acc_mm * 1e-3
    if hacc is not None:
        sigma = hacc
    elif hdop is not None and hdop > 0:
        sigma = hdop * uere
    else:
        sigma = default_sigma
    hdg_acc = getattr(msg, "hdg_acc", 0) or 0          # GPS_RAW_INT (MAVLink 2): degE5, 0 = unknown
    if 0 < hdg_acc < 0xFFFFFFFF:
        sigma_yaw = math.radians(hdg_acc * 1e-5)
    yaw_cd = getattr(msg, "yaw", 0) or 0
    # MAVLink: 0 = no yaw, 36000 = north, UINT16_MAX = configured but unknown; 36001.. invalid
    bad_yaw = 36000 < yaw_cd < 65535
    has_heading = 0 < yaw_cd <= 36000
    finite = all(math.isfinite(v) for v in (lat, lon, alt, sigma, hdop if hdop is not None else 0))
    x, y, z = geodetic_to_local(lat, lon, alt, datum) if finite and abs(lat) <= 90 \
        else (math.nan, math.nan, math.nan)
    theta = yaw_ned_to_theta(math.radians(yaw_cd / 100.0), datum) if has_heading else 0.0
    return {"x": x, "y": y, "z": z, "alt": alt, "theta": theta, "has_heading": has_heading,
            "bad_yaw": bad_yaw, "finite": finite,
            "n_sat": float(msg.satellites_visible if msg.satellites_visible != 255 else 0),
            "fix_type": float(msg.fix_type), "hdop": float(hdop if hdop is not None else -1.0),
            "sigma_h": float(sigma), "sigma_yaw": sigma_yaw, "time_usec": int(msg.time_usec),
            "lat": lat, "lon": lon}


def check_gps_fix(g: dict, t: float, track, limits: GpsLimits, datum: GeoDatum) -> str | None:
    """Why the fix ``g`` (:func:`gps_measurement`, received at ``t``) must not be fused, or None.

    ``track`` (:data:`_GpsTrack`) holds the last accepted fix and the run of refused jumps; it is
    updated here. Reasons, in order: ``no_fix`` (fix type below ``min_fix_type``), ``out_of_range``
    (a non-finite field, lat/lon outside the WGS-84 ranges, altitude more than
    ``max_alt_offset`` from the datum's), ``bad_accuracy`` (HDOP above ``max_hdop``, sigma_h
    outside [``min_sigma``, ``max_sigma``]), ``far_from_datum`` (horizontal distance from the
    datum above ``max_datum_distance``), ``jump`` (farther from the last accepted fix than
    ``max_speed`` x elapsed + ``n_sigma`` x the two fixes' combined sigma; after
    :data:`RESYNC_AFTER` mutually consistent jumps the gate re-synchronises on them and sets
    ``track.cand_run`` to -1 so that the caller can count it). A yaw outside the spec's range
    only drops the heading (counted by the caller as ``bad_yaw``)."""
    if g["fix_type"] < limits.min_fix_type:
        return "no_fix"
    if not g["finite"] or not (-90 <= g["lat"] <= 90 and -180 <= g["lon"] <= 180) \
            or abs(g["alt"] - datum.alt_m) > limits.max_alt_offset:
        return "out_of_range"
    if g["hdop"] > limits.max_hdop or not limits.min_sigma <= g["sigma_h"] <= limits.max_sigma:
        return "bad_accuracy"
    if not math.hypot(g["x"], g["y"]) <= limits.max_datum_distance:
        return "far_from_datum"
    x, y, sig = g["x"], g["y"], g["sigma_h"]
    if track.has_last:
        allow = limits.max_speed * max(t - track.last_t, 0.0) \
            + limits.n_sigma * math.hypot(sig, track.last_sigma)
        if math.hypot(x - track.last_x, y - track.last_y) > allow:
            c_allow = limits.max_speed * max(t - track.cand_t, 0.0) \
                + limits.n_sigma * math.hypot(sig, track.cand_sigma)
            consistent = track.cand_run > 0 and \
                math.hypot(x - track.cand_x, y - track.cand_y) <= c_allow
            track.cand_run = track.cand_run + 1 if consistent else 1
            track.cand_x, track.cand_y, track.cand_t, track.cand_sigma = x, y, t, sig
            if track.cand_run < RESYNC_AFTER:
                return "jump"
            track.cand_run = -1.0
    track.last_x, track.last_y, track.last_t, track.last_sigma, track.has_last = x, y, t, sig, 1.0
    return None


# ------------------------------------------------------------------------------------------
# interface
# ------------------------------------------------------------------------------------------
def _check_url(url: str) -> str:
    if not url.startswith(ALLOWED_SCHEMES):
        raise ValueError(f"MAVLink endpoint {url!r}: use one of {', '.join(ALLOWED_SCHEMES)} "
                         "(network endpoints only; no serial ports, no multicast)")
    return url


def _keep(context, state) -> None:
    state.get_mutable_discrete_state().SetFrom(context.get_discrete_state())
    state.get_mutable_abstract_state().SetFrom(context.get_abstract_state())


class MavlinkInterface(LeafSystem):
    """Owns a pymavlink network connection (or a ``.tlog`` to replay) and its reader thread.

    Outputs ``status`` (:data:`MAV_LINK_STATUS`), ``watchdog`` (1 while silent longer than
    ``watchdog_timeout`` s) and ``errors`` (abstract: the reader's exception texts).
    """

    def __init__(self, url: str | None = None, *, source_system: int = 1,
                 source_component: int = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
                 poll_period: float = 0.005, poll_offset: float = 0.0, watchdog_timeout: float = 0.3,
                 record: str | os.PathLike | None = None, replay: str | os.PathLike | None = None,
                 keep_errors: int = 100):
        super().__init__()
        self.poll_period = float(poll_period)
        self.poll_offset = float(poll_offset)
        self.watchdog_timeout = float(watchdog_timeout)
        self._inboxes: dict[str, list[queue.SimpleQueue]] = {}
        self._errors: collections.deque = collections.deque(maxlen=keep_errors)
        self._c = collections.Counter()
        self._lock = threading.Lock()         # pymavlink's connection is not thread-safe
        self.replay_drops: dict = {}
        self._stop = threading.Event()
        self._thread = None
        self._replay = None
        self.conn = None
        self._log = None
        self._index = None
        self._record_path = None
        if replay is not None:
            self._replay = _tlog_replay(replay)
            self.replay_drops = self._replay.drops
            self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        else:
            self.conn = mavutil.mavlink_connection(_check_url(url), source_system=source_system,
                                                   source_component=source_component,
                                                   autoreconnect=url.startswith("tcp:"))
            self.conn.mav.robust_parsing = True
            self._mav = self.conn.mav
        if record is not None:
            self._record_path = Path(record)
            self._log = open(record, "wb")
            self._t0_us = int(time.time() * 1e6)
            self._index = RecordIndex(self._t0_us * 1e-6)
            # the marker: the log's time 0 (a HEARTBEAT of this node, written, not sent)
            hb = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component).heartbeat_encode(
                mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb.pack(mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component))
            self._write_record(hb.get_msgbuf(), self._t0_us)
        self._xi = self.DeclareDiscreteState(np.zeros(len(MAV_LINK_STATUS)))
        self._ai = self.DeclareAbstractState(Value[object](FrozenTuple()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.poll_period, self.poll_offset,
                                                    timed("read", self._poll))
        self.DeclareVectorOutputPort("status", len(MAV_LINK_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareVectorOutputPort("watchdog", 1,
                                     lambda c, o: o.SetFromVector(
                                         [MavLinkState(self._x(c)).silent]),
                                     prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareAbstractOutputPort("errors", lambda: Value[object](()),
                                       lambda c, o: o.set_value(
                                           c.get_abstract_state(int(self._ai)).get_value()),
                                       prerequisites_of_calc={self.all_state_ticket()})
        if self.conn is not None:
            self._thread = threading.Thread(target=self._reader, name="mavlink-reader",
                                            daemon=True)
            self._thread.start()

    @property
    def mav(self):
        """The pymavlink encoder (``*_encode`` builders)."""
        return self._mav

    # -- reader thread ------------------------------------------------------------------------
    def _reader(self) -> None:
        conn = self.conn
        while not self._stop.is_set():
            try:
                if not conn.select(0.05):
                    continue
                while not self._stop.is_set():
                    with self._lock:
                        m = conn.recv_msg()
                    if m is None:
                        break
                    self._dispatch(m)
            except Exception as exc:  # counted and kept; the thread goes on
                self._c["reader_errors"] += 1
                self._errors.append(f"{type(exc).__name__}: {exc}")
                _log.warning("MAVLink reader error: %r", exc)
                time.sleep(0.02)

    def _dispatch(self, m) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            if "CRC" in reason:
                self._c["bad_crc"] += 1
            elif "unknown" in reason.lower():
                self._c["unknown_msg"] += 1
            else:
                self._c["garbage_bytes"] += len(getattr(m, "data", b"")) or 1
            return
        if kind.startswith("UNKNOWN_"):       # an id this dialect does not know
            self._c["unknown_msg"] += 1
            return
        if self._index is not None:
            with self._index.lock:            # the record, its index entry and the count together
                ts = getattr(m, "_timestamp", None)
                us = max(int(ts * 1e6) if ts else int(time.time() * 1e6), self._t0_us)
                self._write_record(m.get_msgbuf(), us)
                self._index.add(m, _key_text(m), us - self._t0_us)
                self._c["rx"] += 1
        else:
            self._c["rx"] += 1
        for box in self._inboxes.get(kind, ()):
            box.put(m)

    def _reader_error(self, text: str) -> None:
        self._c["reader_errors"] += 1
        self._errors.append(text)

    # -- used by subscribers and publishers ------------------------------------------------
    def subscribe(self, kind: str) -> queue.SimpleQueue:
        box: queue.SimpleQueue = queue.SimpleQueue()
        self._inboxes.setdefault(kind, []).append(box)
        return box

    def take(self, box: queue.SimpleQueue, kinds: Sequence[str], t: float) -> list:
        """Messages of ``kinds`` consumed at simulated time ``t`` (recorded when recording)."""
        if self._replay is not None:
            return self._replay.take(kinds, t)
        out = drain(box)
        if out and self._index is not None:
            self._index.take(out, t)
        return out

    def _write_record(self, buf: bytes, t_us: int) -> None:
        """One tlog record: 8-byte big-endian microseconds since the epoch, then the packet."""
        if self._log is not None:
            self._log.write(struct.pack(">Q", int(t_us)) + bytes(buf))

    def send(self, msg, t: float) -> bool:
        """Send a pymavlink message object (counted; errors are counted and kept)."""
        if self.conn is None:
            self._c["tx"] += 1
            return True
        try:
            with self._lock:
                self.conn.mav.send(msg)
            if self._index is not None:
                with self._index.lock:
                    self._write_record(msg.get_msgbuf(), int(time.time() * 1e6))
            self._c["tx"] += 1
            return True
        except Exception as exc:
            self._c["tx_errors"] += 1
            self._errors.append(f"send {type(exc).__name__}: {exc}")
            return False

    # -- periodic poll ---------------------------------------------------------------------
    def _x(self, context):
        return context.get_discrete_state(self._xi).get_value()

    def _poll(self, context, state):
        t = context.get_time()
        x = MavLinkState(self._x(context).copy())
        c = self._c
        if self._replay is not None:
            n_rx = self._replay.count(t)
        else:
            n_rx = c["rx"]
            x.seq_lost = getattr(self.conn, "mav_loss", 0)
            if self._index is not None:
                self._index.count(t, upto=int(n_rx))
        if n_rx > x.rx_msgs:
            x.t_last_rx = t
        x.rx_msgs, x.bad_crc, x.garbage_bytes = n_rx, c["bad_crc"], c["garbage_bytes"]
        x.unknown_msg, x.reader_errors = c["unknown_msg"], c["reader_errors"]
        silent = (t - x.t_last_rx) > self.watchdog_timeout
        if silent and x.silent == 0:
            x.silences += 1
        x.silent = 1.0 if silent else 0.0
        x.tx_msgs, x.tx_errors = c["tx"], c["tx_errors"]
        state.get_mutable_discrete_state(self._xi).set_value(x[:])
        state.get_mutable_abstract_state(int(self._ai)).set_value(FrozenTuple(self._errors))
        return EventStatus.Succeeded()

    def _calc_status(self, context, output):
        x = MavLinkState(self._x(context).copy())
        x.t_last_rx = context.get_time() - x.t_last_rx       # -> silence_s
        output.SetFromVector(x[:])

    def __enter__(self) -> "MavlinkInterface":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the reader thread, close the connection and the recording (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception as exc:
                _log.debug("close: %r", exc)
            self.conn = None
        if self._log is not None:
            with self._index.lock:
                self._log.close()
                self._log = None
            self._index.save(index_path(self._record_path))


def _key_text(m) -> str:
    """A message's key in the replay index: type and sender (the bridge's own messages have its id)."""
    return f"{m.get_type()}/{m.get_srcSystem()}/{m.get_srcComponent()}"


def read_tlog(path) -> tuple[list, dict, int | None]:
    """``(records, drops, t0_us)``: ``(t_us, message)`` of every readable record of a tlog, the
    drops by reason, and the stamp of the first record.

    A tlog is a sequence of records, each an 8-byte big-endian microsecond stamp and one MAVLink
    packet. A record whose packet does not parse (bad CRC, bad magic, truncated) is dropped and
    counted (``bad_record``), and the reader re-synchronises on the next byte position where a
    plausible stamp (within a day of the previous good one) is followed by a MAVLink magic byte;
    the bytes skipped are counted (``skipped_bytes``). ``UNKNOWN_<id>`` messages are counted as
    ``unknown_msg`` and left out. The first record's stamp is read even when its packet is
    damaged, so a damaged marker does not shift the time base."""
    return parse_tlog_bytes(Path(path).read_bytes())


def parse_tlog_bytes(data: bytes) -> tuple[list, dict, int | None]:
    """:func:`read_tlog` on the bytes of a tlog."""
    mav = mavlink.MAVLink(None)
    out, drops = [], collections.Counter()
    i, n, t_prev, first = 0, len(data), None, None

    def packet_len(j):
        if j >= n:
            return None
        if data[j] == 0xFD and j + 3 <= n:
            return 12 + data[j + 1] + (13 if data[j + 2] & 0x01 else 0)
        if data[j] == 0xFE and j + 2 <= n:
            return 8 + data[j + 1]
        return None

    def plausible(j):
        if j + 9 > n or data[j + 8] not in (0xFD, 0xFE):
            return False
        ts = struct.unpack(">Q", data[j:j + 8])[0]
        ref = t_prev if t_prev is not None else first
        return ref is None or abs(ts - ref) <= 86_400_000_000

    while i + 9 <= n:
        ts = struct.unpack(">Q", data[i:i + 8])[0]
        if first is None:
            first = ts
        L = packet_len(i + 8)
        msg = None
        if L is not None and i + 8 + L <= n:
            try:
                msg = mav.decode(bytearray(data[i + 8:i + 8 + L]))
            except Exception:
                msg = None
        if msg is None:
            drops["bad_record"] += 1
            j = i + 1
            while j + 9 <= n and not plausible(j):
                j += 1
            drops["skipped_bytes"] += min(j, n) - i
            i = j
            continue
        if msg.get_type().startswith("UNKNOWN_"):
            drops["unknown_msg"] += 1
        else:
            msg._timestamp = ts * 1e-6
            out.append((ts, msg))
        t_prev = ts
        i += 8 + L
    if i < n:
        drops["skipped_bytes"] += n - i
    return out, dict(drops), first


def _tlog_replay(path) -> TimedQueues:
    """Messages of a tlog written by :class:`MavlinkInterface`, by type, timed from its first
    record (the marker heartbeat at t = 0, whose stamp counts even when its packet is damaged).

    With the recording's replay index (``mavlink.tlog.polls.npz``) each received message is handed out
    at the poll that took it live and counted at the poll that counted it (the tlog's stamps are
    receive and send times, and it holds the outgoing messages too); without one (a tlog from
    elsewhere) every record counts as received at its stamp."""
    recs, drops, t0 = read_tlog(path)
    body = [(ts, m) for k, (ts, m) in enumerate(recs)
            if not (k == 0 and ts == t0 and m.get_type() == "HEARTBEAT")]      # the marker
    index = load_index(path)
    drops = dict(drops)
    if index is None:
        q = TimedQueues([(round((ts - t0) * 1e-6, 6), m.get_type(), m) for ts, m in body])
    else:
        paired, missing = align([(_key_text(m), ts - t0, m) for ts, m in body], index, 0.5)
        q = TimedQueues([(taken, m.get_type(), m) for _, taken, _, m in paired if math.isfinite(taken)],
                        counted=[(c, m.get_type()) for c, _, _, m in paired if math.isfinite(c)])
        if missing:
            drops["not_in_log"] = missing
    q.drops = drops
    return q


# ------------------------------------------------------------------------------------------
# subscribers
# ------------------------------------------------------------------------------------------
class MavlinkGpsSubscriber(LeafSystem):
    """GPS fixes (GPS_RAW_INT, GPS_INPUT, HIL_GPS) -> the core's ``global_reply``.

    Every fix passes :func:`check_gps_fix` (``limits``: :class:`GpsLimits`, whose ``max_speed``
    is replaced by ``max_speed`` when given); a refused fix is counted by reason on ``status`` and
    never delivered (the estimator goes on with local data). A repeated or older ``time_usec`` is
    a duplicate / out-of-order fix; a jump back of more than 2 s is a receiver restart (counted,
    re-synced). R_xx = R_yy = sigma_h^2; R_tt = sigma_yaw^2 (the fix's hdg_acc, else ``sigma_yaw``)
    when the fix carries a valid heading, else :data:`NO_HEADING_VAR`. ``T_cam`` = ``T_ss`` = ``gps_delay`` (receiver
    latency: a streamed fix's age at reception, whenever the request rose),
    ``t_capture`` = receive time - ``gps_delay``.

    Inputs (both optional): ``request`` -- when connected, a fix is delivered only while it is 1
    (event-based correction), otherwise every valid fix
    is; ``pose_velocity`` [x, y, theta, vx_W, vy_W] -- sampled when a fix is delivered, it fills
    ``x_ev, y_ev, vx_e, vy_e`` for the delay compensation (8.1)/(8.2).
    Outputs: ``global_reply`` (:data:`GLOBAL_REPLY`), ``fix`` (:data:`GPS_FIX`, the last fix that
    passed the gate), ``n_sat`` (1, for the estimator's N_sat gate) and ``status``
    (:data:`GPS_STATUS`).
    """

    def __init__(self, iface: MavlinkInterface, datum: GeoDatum, *,
                 message_types: Sequence[str] = GPS_TYPES, sysid: int | None = None,
                 min_fix_type: int = 2, uere: float = 1.5, sigma_yaw: float = 0.05,
                 gps_delay: float = 0.0, limits: GpsLimits | None = None,
                 max_speed: float | None = None):
        super().__init__()
        for k in message_types:
            if k not in GPS_TYPES:
                raise ValueError(f"{k!r} is not a GPS message; use {GPS_TYPES}")
        self._iface = iface
        self._datum = datum
        self._kinds = tuple(message_types)
        self._sysid = sysid
        lim = limits or GpsLimits(min_fix_type=min_fix_type)
        if max_speed is not None:
            lim = dataclasses.replace(lim, max_speed=float(max_speed))
        self.limits = lim
        self._uere, self._sigma_yaw, self._delay = uere, sigma_yaw, gps_delay
        self._box = queue.SimpleQueue()
        for k in self._kinds:
            iface._inboxes.setdefault(k, []).append(self._box)
        n_r, n_f, n_s = len(GLOBAL_REPLY), len(GPS_FIX), len(GPS_STATUS)
        self._o = (0, n_r, n_r + n_f, n_r + n_f + n_s)
        self._xi = self.DeclareDiscreteState(n_r + n_f + n_s + len(_GpsTrack.get_fields()))
        self._req = self.DeclareVectorInputPort("request", 1)
        self._pv = self.DeclareVectorInputPort("pose_velocity", 5)
        self.DeclarePeriodicUnrestrictedUpdateEvent(iface.poll_period, iface.poll_offset,
                                                    timed("read", self._update))
        self.DeclareVectorOutputPort("global_reply", n_r,
                                     lambda c, o: o.SetFromVector(self._x(c)[0:n_r]),
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("fix", n_f,
                                     lambda c, o: o.SetFromVector(self._x(c)[n_r:n_r + n_f]),
                                     prerequisites_of_calc={self.xd_ticket()})
        i_ns = n_r + GPS_FIX.index("n_sat")
        self.DeclareVectorOutputPort("n_sat", 1,
                                     lambda c, o: o.SetFromVector([self._x(c)[i_ns]]),
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort("status", n_s, self._calc_status,
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})

    def _x(self, context):
        return context.get_discrete_state(self._xi).get_value()

    def _calc_status(self, context, output):
        s0 = self._o[2]
        st = GpsStatus(self._x(context)[s0:s0 + len(GPS_STATUS)].copy())
        st.age = context.get_time() - st.age if st.count > 0 else math.inf
        output.SetFromVector(st[:])

    def _update(self, context, state):
        t = context.get_time()
        xv = self._x(context).copy()
        r0, f0, s0, e0 = self._o
        reply = GlobalReply(xv[r0:f0])
        fix = GpsFix(xv[f0:s0])
        st = GpsStatus(xv[s0:e0])
        tr = _GpsTrack(xv[e0:])
        connected = self._req.HasValue(context)
        req = self._req.Eval(context)[0] > 0.5 if connected else True
        if req and tr.req_prev < 0.5:
            tr.t_req = t
            if self._pv.HasValue(context):
                tr.x_ev, tr.y_ev, tr.theta_ev, tr.vx_e, tr.vy_e = self._pv.Eval(context)
        tr.req_prev = 1.0 if req else 0.0
        for m in self._iface.take(self._box, self._kinds, t):
            if self._sysid is not None and m.get_srcSystem() != self._sysid:
                continue
            g = gps_measurement(m, self._datum, uere=self._uere, sigma_yaw=self._sigma_yaw)
            if not (-90 <= g["lat"] <= 90 and -180 <= g["lon"] <= 180):
                st.out_of_range += 1
                continue
            if tr.has_time:
                d = g["time_usec"] - tr.last_time_usec
                if d == 0:
                    st.duplicate += 1
                    continue
                if d < 0:
                    if -d <= RESTART_GAP_S * 1e6:
                        st.out_of_order += 1
                        continue
                    st.restarts += 1
            tr.last_time_usec, tr.has_time = g["time_usec"], 1.0
            st.count += 1
            st.age = t                        # time of the last fix; status turns it into an age
            st.fix_type, st.hdop, st.sigma_h = g["fix_type"], g["hdop"], g["sigma_h"]
            st.has_heading = float(g["has_heading"])
            reason = check_gps_fix(g, t, tr, self.limits, self._datum)
            fix.valid = 0.0
            if reason is not None:
                setattr(st, reason, getattr(st, reason) + 1)
                continue
            if tr.cand_run < 0:
                st.resyncs += 1
                tr.cand_run = 0.0
            if g["bad_yaw"]:
                st.bad_yaw += 1
            r_tt = g["sigma_yaw"] ** 2 if g["has_heading"] else NO_HEADING_VAR
            r_xy = g["sigma_h"] ** 2
            t_cap = t - self._delay
            fix[:] = (g["x"], g["y"], g["theta"], 1.0, t_cap, self._delay, r_xy, r_xy, r_tt,
                      g["n_sat"])
            if not req:
                st.not_requested += 1
                continue
            # A streamed fix is gps_delay old when it arrives, however long the request waited for it:
            # T_cam = T_ss = that age, so (8.1)'s dT = T_cam + (T_ss - T_cam)/2 and the history's
            # capture time are the fix's own, and the pose for (8.1)/(8.2) is the one at reception.
            # (T_ss = time since the request rose put the capture T_ss/2 in the past: up to 125 ms at
            # 4 Hz, and after a GPS gap beyond the history's horizon every later fix was refused as
            # too old while the request stayed up: 10 s without a correction in a 60-s demo.)
            theta = g["theta"]
            pv = self._pv.Eval(context) if self._pv.HasValue(context) else None
            if pv is not None:
                tr.x_ev, tr.y_ev, tr.theta_ev, tr.vx_e, tr.vy_e = pv
                if not g["has_heading"]:
                    theta = pv[2]                  # (8.2) replaces theta: keep the estimate's
            age = self._delay
            reply[:] = (reply.seq + 1, g["x"], g["y"], theta, age, age, t, r_xy, r_xy,
                        r_tt, g["n_sat"], tr.vx_e, tr.vy_e, tr.x_ev, tr.y_ev, 1.0, t_cap,
                        0.0, 0.0)   # T_age, T_hold: not stamped (the age is T_cam = T_ss)
            st.delivered += 1
        xv[r0:f0], xv[f0:s0], xv[s0:e0], xv[e0:] = reply[:], fix[:], st[:], tr[:]
        state.get_mutable_discrete_state(self._xi).set_value(xv)
        return EventStatus.Succeeded()


def parse_setpoint(m, datum: GeoDatum, body_frames) -> tuple[str, dict]:
    """One SET_POSITION_TARGET_LOCAL_NED as ``(verdict, fields)``: verdict ``ok``, ``rejected``
    (a frame / mask combination it cannot use) or ``non_finite`` (a used field is NaN or inf: a
    yaw of inf would raise inside the simulation, a NaN velocity would poison the wheel PIDs)."""
    mask = m.type_mask
    use_pos = not (mask & 0b11)
    use_vel = not (mask & 0b11000)
    use_yaw = not (mask & 1024)
    use_rate = not (mask & 2048)
    out = {}
    if m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and (use_pos or use_yaw):
        used = ([m.x, m.y] if use_pos else []) + ([m.yaw] if use_yaw else [])
        if not all(math.isfinite(v) for v in used):
            return "non_finite", out
        if use_pos:
            out["has_position"] = 1.0
            out["x"], out["y"] = ned_to_w(m.x, m.y, datum)
        if use_yaw:
            out["has_yaw"], out["theta"] = 1.0, yaw_ned_to_theta(m.yaw, datum)
    elif m.coordinate_frame in body_frames and (use_vel or use_rate):
        used = ([m.vx] if use_vel else []) + ([m.yaw_rate] if use_rate else [])
        if not all(math.isfinite(v) for v in used):
            return "non_finite", out
        out["has_velocity"] = 1.0
        out["v"] = m.vx if use_vel else 0.0
        out["w"] = -m.yaw_rate if use_rate else 0.0
    else:
        return "rejected", out
    return "ok", out


class MavlinkSetpointSubscriber(LeafSystem):
    """SET_POSITION_TARGET_LOCAL_NED from an external controller -> ``setpoint`` (:data:`SETPOINT`).

    Position targets (MAV_FRAME_LOCAL_NED) become (x, y) in W; velocity targets in a body frame
    (BODY_NED, BODY_OFFSET_NED, BODY_FRD) become the forward speed ``v`` and yaw rate ``w``
    (counter-clockwise). ``type_mask`` decides which fields are used; other frames are rejected
    and counted, and so is a message with a non-finite used field (:func:`parse_setpoint`).
    Messages for another ``target_system`` are ignored and counted. ``status``:
    :data:`SETPOINT_STATUS`.
    """

    BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED,
                   getattr(mavlink, "MAV_FRAME_BODY_FRD", 12))

    def __init__(self, iface: MavlinkInterface, datum: GeoDatum = GeoDatum(0.0, 0.0), *,
                 target_system: int | None = None):
        super().__init__()
        self._iface, self._datum, self._target = iface, datum, target_system
        self._box = iface.subscribe("SET_POSITION_TARGET_LOCAL_NED")
        self._xi = self.DeclareDiscreteState(len(_SetpointState.get_fields()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(iface.poll_period, iface.poll_offset,
                                                    timed("read", self._update))
        self.DeclareVectorOutputPort("setpoint", len(SETPOINT), self._calc,
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})
        self.DeclareVectorOutputPort("status", len(SETPOINT_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.xd_ticket()})

    def _calc(self, context, output):
        x = Setpoint(context.get_discrete_state(self._xi).get_value()[:len(SETPOINT)].copy())
        x.age = context.get_time() - x.age if x.count > 0 else math.inf
        output.SetFromVector(x[:])

    def _calc_status(self, context, output):
        x = _SetpointState(context.get_discrete_state(self._xi).get_value())
        output.SetFromVector([x.count, x.rejected, x.non_finite, x.other_target])

    def _update(self, context, state):
        msgs = self._iface.take(self._box, ("SET_POSITION_TARGET_LOCAL_NED",), context.get_time())
        if not msgs:
            _keep(context, state)
            return EventStatus.DidNothing()
        x = _SetpointState(context.get_discrete_state(self._xi).get_value().copy())
        for m in msgs:
            if self._target is not None and m.target_system not in (0, self._target):
                x.other_target += 1
                continue
            verdict, fields = parse_setpoint(m, self._datum, self.BODY_FRAMES)
            if verdict != "ok":
                setattr(x, verdict, getattr(x, verdict) + 1)
                continue
            for k, v in fields.items():
                setattr(x, k, v)
            x.count += 1
            x.age = context.get_time()        # time of the last set-point; output: its age
        state.get_mutable_discrete_state(self._xi).set_value(x[:])
        return EventStatus.Succeeded()


# ------------------------------------------------------------------------------------------
# publishers
# ------------------------------------------------------------------------------------------
class _MavPublisher(LeafSystem):
    def __init__(self, iface: MavlinkInterface, period: float, trigger: str, offset: float = 0.0):
        super().__init__()
        self._iface = iface
        self.counts = {"sent": 0, "invalid": 0}
        pub = timed("write", self._publish)
        if trigger == "periodic":
            self.DeclarePeriodicPublishEvent(period, offset, pub)
        elif trigger == "per_step":
            self.DeclarePerStepPublishEvent(pub)
        elif trigger == "forced":
            self.DeclareForcedPublishEvent(pub)
        else:
            raise ValueError(f"trigger {trigger!r}: use periodic, per_step or forced")

    def _publish(self, context):
        msg = self.make(context)
        if msg is None:
            self.counts["invalid"] += 1
            return EventStatus.DidNothing()
        if self._iface.send(msg, context.get_time()):
            self.counts["sent"] += 1
        return EventStatus.Succeeded()


def pose_covariance_to_ned21(P: np.ndarray, datum: GeoDatum) -> list:
    """3x3 covariance of (x, y, theta) in W -> MAVLink's 21-entry upper triangle of the 6x6
    covariance of (x, y, z, roll, pitch, yaw) in LOCAL_NED (z, roll, pitch: 0, planar robot)."""
    c, s = math.cos(datum.yaw), math.sin(datum.yaw)
    J = np.array([[s, c, 0.0], [c, -s, 0.0], [0.0, 0.0, -1.0]])   # (north, east, yaw) per W
    Pn = J @ np.asarray(P).reshape(3, 3) @ J.T
    C = np.zeros((6, 6))
    idx = (0, 1, 5)
    for i, a in enumerate(idx):
        for j, b in enumerate(idx):
            C[a, b] = Pn[i, j]
    return [float(C[i, j]) for i in range(6) for j in range(i, 6)]


class MavlinkOdometryPublisher(_MavPublisher):
    """ODOMETRY (LOCAL_NED pose, BODY_FRD velocity) with the pose covariance, every ``period``.

    Inputs: ``pose`` [x, y, theta] in W, ``pose_covariance`` (9, row-major, W) and ``velocity``
    [v, w] (body forward speed, yaw rate counter-clockwise; optional, NaN-covariance if absent).
    """

    def __init__(self, iface: MavlinkInterface, datum: GeoDatum = GeoDatum(0.0, 0.0), *,
                 period: float = TS, trigger: str = "periodic",
                 estimator_type: int = mavlink.MAV_ESTIMATOR_TYPE_GPS_INS, offset: float = 0.0):
        super().__init__(iface, period, trigger, offset)
        self._datum, self._est = datum, estimator_type
        self._pose = self.DeclareVectorInputPort("pose", 3)
        self._cov = self.DeclareVectorInputPort("pose_covariance", 9)
        self._vel = self.DeclareVectorInputPort("velocity", 2)

    def make(self, context):
        p = self._pose.Eval(context)
        P = self._cov.Eval(context)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(P))):
            return None
        n, e = w_to_ned(p[0], p[1], self._datum)
        yaw = theta_to_yaw_ned(p[2], self._datum)
        q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        v, w = (self._vel.Eval(context) if self._vel.HasValue(context) else (0.0, 0.0))
        vcov = [math.nan] + [0.0] * 20
        return self._iface.mav.odometry_encode(
            int(context.get_time() * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
            n, e, 0.0, q, float(v), 0.0, 0.0, 0.0, 0.0, -float(w),
            pose_covariance_to_ned21(P, self._datum), vcov, 0, self._est, 100)


class MavlinkLocalPositionPublisher(_MavPublisher):
    """LOCAL_POSITION_NED from ``pose`` [x, y, theta] and optional ``velocity_W`` [vx, vy]."""

    def __init__(self, iface: MavlinkInterface, datum: GeoDatum = GeoDatum(0.0, 0.0), *,
                 period: float = TS, trigger: str = "periodic", offset: float = 0.0):
        super().__init__(iface, period, trigger, offset)
        self._datum = datum
        self._pose = self.DeclareVectorInputPort("pose", 3)
        self._vel = self.DeclareVectorInputPort("velocity_W", 2)

    def make(self, context):
        p = self._pose.Eval(context)
        if not np.all(np.isfinite(p)):
            return None
        n, e = w_to_ned(p[0], p[1], self._datum)
        vx, vy = self._vel.Eval(context) if self._vel.HasValue(context) else (0.0, 0.0)
        vn, ve = w_to_ned(vx, vy, GeoDatum(0, 0, 0, self._datum.yaw))
        return self._iface.mav.local_position_ned_encode(
            int(context.get_time() * 1e3) & 0xFFFFFFFF, n, e, 0.0, vn, ve, 0.0)


class MavlinkHeartbeatPublisher(_MavPublisher):
    """HEARTBEAT of the estimator node (a ground rover without an autopilot), every ``period``."""

    def __init__(self, iface: MavlinkInterface, *, period: float = 1.0,
                 mav_type: int = mavlink.MAV_TYPE_GROUND_ROVER):
        super().__init__(iface, period, "periodic")
        self._type = mav_type

    def make(self, context):
        return self._iface.mav.heartbeat_encode(self._type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                mavlink.MAV_STATE_ACTIVE)


DEFAULT_DATUM = GeoDatum(41.3851, 2.1734, 12.0)
"""Datum the emulators and the HIL runner share unless told otherwise."""


class SetpointFollower(LeafSystem):
    """Turns an external controller's ``setpoint`` (:data:`SETPOINT`) into wheel PWM.

    A body-velocity set-point (v, w) gives the wheel-speed references by the inverse of (3.13); a
    position set-point is chased with pure pursuit (``models.navigation``) at ``v_ref``. The wheel
    PIDs are ``models.navigation.pid_step``. A set-point older than ``timeout`` stops the robot.
    Inputs ``setpoint``, ``pose`` [x, y, theta], ``wheel_speed`` [v_L, v_R] (m/s); output ``pwm``.
    A step whose reference or wheel speed is not finite outputs 0 and leaves the PID state alone.
    """

    def __init__(self, params=None, Ts: float = TS, v_ref: float = 0.13, timeout: float = 1.0,
                 arrive_radius: float = 0.05):
        super().__init__()
        from evloc_drake.models import differential as D
        from evloc_drake.models import navigation as N
        from evloc_drake.models.params import DIFFERENTIAL_NXT
        self._D, self._N = D, N
        self._p = params or DIFFERENTIAL_NXT
        self._Ts, self._v, self._timeout, self._r_arrive = Ts, v_ref, timeout, arrive_radius
        self._sp = self.DeclareVectorInputPort("setpoint", len(SETPOINT))
        self._pose = self.DeclareVectorInputPort("pose", 3)
        self._ws = self.DeclareVectorInputPort("wheel_speed", 2)
        self._xi = self.DeclareDiscreteState(np.zeros(6))       # pwm(2), integral(2), prev_e(2)
        self.DeclarePeriodicDiscreteUpdateEvent(Ts, 0.0, self._step)
        self.DeclareVectorOutputPort(
            "pwm", 2, lambda c, o: o.SetFromVector(c.get_discrete_state(self._xi).get_value()[:2]),
            prerequisites_of_calc={self.xd_ticket()})

    def _step(self, context, discrete_state):
        sp = dict(zip(SETPOINT, self._sp.Eval(context)))
        x = context.get_discrete_state(self._xi).get_value()
        r = self._p.wheel_radius
        ref = (0.0, 0.0)
        if sp["count"] > 0 and sp["age"] <= self._timeout:
            if sp["has_velocity"]:
                ref = self._D.body_to_wheels(sp["v"], sp["w"], self._p.wheel_track)
            elif sp["has_position"]:
                pose = self._pose.Eval(context)
                if math.hypot(sp["x"] - pose[0], sp["y"] - pose[1]) > self._r_arrive:
                    ref = self._N.pure_pursuit_differential(pose, (sp["x"], sp["y"]), self._v,
                                                            self._p.wheel_track)
        ref = np.asarray(ref, float) / r
        meas = np.asarray(self._ws.Eval(context), float) / r
        if not (np.all(np.isfinite(ref)) and np.all(np.isfinite(meas))):
            # a non-finite reference or wheel speed must not enter the PID integral for good:
            # stop the wheels this step and keep the integral
            discrete_state.get_mutable_vector(self._xi).SetFromVector(
                np.concatenate([[0.0, 0.0], x[2:6]]))
            return
        st = self._N.PidState(integral=x[2:4].copy(), prev_error=x[4:6].copy())
        u, st, _ = self._N.pid_step(st, ref, meas, self._Ts)
        discrete_state.get_mutable_vector(self._xi).SetFromVector(
            np.concatenate([u, st.integral, st.prev_error]))
