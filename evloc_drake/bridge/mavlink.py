"""MAVLink bridge: Drake systems over a pymavlink network endpoint (no serial ports).

:class:`MavlinkInterface` owns one ``mavutil.mavlink_connection`` on ``udpin:``, ``udpout:``,
``tcp:`` or ``tcpin:`` and one reader thread that parses everything, sorts messages into
per-type inboxes and counts what is not a message (bad CRC, garbage bytes, unknown ids, gaps in
the senders' sequence numbers). Subscribers drain their inbox in a periodic unrestricted update,
exactly like the CAN bridge (:mod:`evloc_drake.bridge.can`), so the same record / exact replay
holds: every consumed message is written to a MAVLink ``.tlog`` stamped with the poll time.

GPS fixes (GPS_RAW_INT, GPS_INPUT, HIL_GPS) become the core's global measurement in the local
world frame W (x east, y north of a :class:`GeoDatum`, optionally rotated); the horizontal
accuracy, or HDOP times a user range error, gives R. The fix is published on ``global_reply``
with the ARCHITECTURE.md layout, so the N_sat gate and R scaling of the filters work unchanged.

Frames on the wire are MAVLink's: LOCAL_NED (x north, y east, z down, yaw clockwise from north).
W is x east, y north, theta counter-clockwise from east (the datum's ``yaw`` rotates it).
"""
from __future__ import annotations

import collections
import logging
import math
import os
import queue
import struct
import threading
import time
from dataclasses import dataclass
from typing import Sequence

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pydrake.common.value import Value  # noqa: E402
from pydrake.systems.framework import EventStatus, LeafSystem  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from evloc_drake.bridge._replay import TimedQueues, drain  # noqa: E402
from evloc_drake.bridge.clock import timed  # noqa: E402
from evloc_drake.models.params import TS  # noqa: E402
from evloc_drake.systems.link import REPLY_FIELDS  # noqa: E402

_log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

ALLOWED_SCHEMES = ("udpin:", "udpout:", "tcp:", "tcpin:")
GPS_TYPES = ("GPS_RAW_INT", "GPS_INPUT", "HIL_GPS")
NO_HEADING_VAR = 1.0e6
"""R_tt given with a fix that carries no heading: the filter's theta is left alone."""
RESTART_GAP_S = 2.0

#: MavlinkInterface ``status`` layout.
MAV_LINK_STATUS = ("rx_msgs", "bad_crc", "garbage_bytes", "unknown_msg", "seq_lost",
                   "reader_errors", "silent", "silence_s", "silences", "tx_msgs", "tx_errors")
#: The core's ``global_reply`` layout (``evloc_drake.systems.link.REPLY_FIELDS``).
GLOBAL_REPLY = REPLY_FIELDS
#: MavlinkGpsSubscriber ``fix``: the last fix, valid or not, laid out like the simulated global
#: sensor's ``measurement`` (pose, validity, capture time, processing time, R diagonal, N_sat).
GPS_FIX = ("x", "y", "theta", "valid", "t_capture", "T_proc", "R_xx", "R_yy", "R_tt", "n_sat")
#: MavlinkGpsSubscriber ``status`` layout.
GPS_STATUS = ("count", "age", "delivered", "no_fix", "out_of_range", "duplicate", "out_of_order",
              "restarts", "not_requested", "fix_type", "hdop", "sigma_h", "has_heading")
#: MavlinkSetpointSubscriber ``setpoint`` layout.
SETPOINT = ("count", "age", "has_position", "x", "y", "has_velocity", "v", "w", "has_yaw",
            "theta", "rejected")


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
    ``default_sigma``. Heading comes from the optional ``yaw`` field (centidegrees, 0 = none).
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
    yaw_cd = getattr(msg, "yaw", 0) or 0
    x, y, _ = geodetic_to_local(lat, lon, alt, datum)
    has_heading = yaw_cd != 0
    theta = yaw_ned_to_theta(math.radians(yaw_cd / 100.0), datum) if has_heading else 0.0
    return {"x": x, "y": y, "theta": theta, "has_heading": has_heading,
            "n_sat": float(msg.satellites_visible if msg.satellites_visible != 255 else 0),
            "fix_type": float(msg.fix_type), "hdop": float(hdop if hdop is not None else -1.0),
            "sigma_h": float(sigma), "sigma_yaw": sigma_yaw, "time_usec": int(msg.time_usec),
            "lat": lat, "lon": lon}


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
                 poll_period: float = 0.005, watchdog_timeout: float = 0.3,
                 record: str | os.PathLike | None = None, replay: str | os.PathLike | None = None,
                 keep_errors: int = 100):
        super().__init__()
        self.poll_period = float(poll_period)
        self.watchdog_timeout = float(watchdog_timeout)
        self._inboxes: dict[str, list[queue.SimpleQueue]] = {}
        self._errors: collections.deque = collections.deque(maxlen=keep_errors)
        self._c = collections.Counter()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None
        self._replay = None
        self.conn = None
        self._log = None
        if replay is not None:
            self._replay = _tlog_replay(replay)
            self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        else:
            self.conn = mavutil.mavlink_connection(_check_url(url), source_system=source_system,
                                                   source_component=source_component,
                                                   autoreconnect=url.startswith("tcp:"))
            self.conn.mav.robust_parsing = True
            self._mav = self.conn.mav
        if record is not None:
            self._log = open(record, "wb")
            self._t0_us = int(time.time() * 1e6)
            hb = self._mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER,
                                            mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._write_tlog(hb.pack(self._mav), 0.0)
        # [rx, bad_crc, garbage, unknown, seq_lost, reader_err, silent, t_last_rx, silences, tx, tx_err]
        self._xi = self.DeclareDiscreteState(np.zeros(len(MAV_LINK_STATUS)))
        self._ai = self.DeclareAbstractState(Value[object](()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.poll_period, 0.0,
                                                    timed("read", self._poll))
        self.DeclareVectorOutputPort("status", len(MAV_LINK_STATUS), self._calc_status,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareVectorOutputPort("watchdog", 1,
                                     lambda c, o: o.SetFromVector([self._x(c)[6]]),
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
        if out and self._log is not None:
            for m in out:
                self._write_tlog(m.get_msgbuf(), t)
        return out

    def _write_tlog(self, buf: bytes, t: float) -> None:
        self._log.write(struct.pack(">Q", self._t0_us + int(round(t * 1e6))) + bytes(buf))

    def send(self, msg, t: float) -> bool:
        """Send a pymavlink message object (counted; errors are counted and kept)."""
        if self.conn is None:
            self._c["tx"] += 1
            return True
        try:
            with self._lock:
                self.conn.mav.send(msg)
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
        x = self._x(context).copy()
        c = self._c
        if self._replay is not None:
            n_rx = self._replay.count(t)
        else:
            n_rx = c["rx"]
            x[4] = getattr(self.conn, "mav_loss", 0)
        if n_rx > x[0]:
            x[7] = t
        x[0], x[1], x[2], x[3] = n_rx, c["bad_crc"], c["garbage_bytes"], c["unknown_msg"]
        x[5] = c["reader_errors"]
        silent = (t - x[7]) > self.watchdog_timeout
        if silent and x[6] == 0:
            x[8] += 1
        x[6] = 1.0 if silent else 0.0
        x[9], x[10] = c["tx"], c["tx_errors"]
        state.get_mutable_discrete_state(self._xi).set_value(x)
        state.get_mutable_abstract_state(int(self._ai)).set_value(tuple(self._errors))
        return EventStatus.Succeeded()

    def _calc_status(self, context, output):
        x = self._x(context).copy()
        x[7] = context.get_time() - x[7]
        output.SetFromVector(x)

    def close(self) -> None:
        """Stop the reader thread, close the connection and the recording."""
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
            self._log.close()
            self._log = None


def _tlog_replay(path) -> TimedQueues:
    """Messages of a tlog written by :class:`MavlinkInterface`, by type, timed from its marker heartbeat."""
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    entries, t0 = [], None
    while True:
        m = conn.recv_msg()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            continue
        if t0 is None:
            t0 = m._timestamp       # the marker heartbeat at t = 0
            continue
        entries.append((round(m._timestamp - t0, 6), m.get_type(), m))
    conn.close()
    return TimedQueues(entries)


# ------------------------------------------------------------------------------------------
# subscribers
# ------------------------------------------------------------------------------------------
class MavlinkGpsSubscriber(LeafSystem):
    """GPS fixes (GPS_RAW_INT, GPS_INPUT, HIL_GPS) -> the core's ``global_reply``.

    A fix with ``fix_type < min_fix_type`` or lat/lon outside [-90, 90] x [-180, 180] is counted
    and never delivered (the estimator goes on with local data). A repeated or older
    ``time_usec`` is a duplicate / out-of-order fix; a jump back of more than 2 s is a receiver
    restart (counted, re-synced). R_xx = R_yy = sigma_h^2; R_tt = ``sigma_yaw``^2 when the fix
    carries a heading, else :data:`NO_HEADING_VAR`. ``T_cam`` = ``gps_delay`` (receiver latency),
    ``t_capture`` = receive time - ``gps_delay``.

    Inputs (both optional): ``request`` -- when connected, a fix is delivered only while it is 1
    (event-based correction; ``T_ss`` is the time since the request rose), otherwise every valid fix
    is; ``pose_velocity`` [x, y, theta, vx_W, vy_W] -- sampled when the request rises, it fills
    ``x_ev, y_ev, vx_e, vy_e`` for the delay compensation (8.1)/(8.2).
    Outputs: ``global_reply`` (:data:`GLOBAL_REPLY`), ``fix`` (:data:`GPS_FIX`), ``n_sat`` (1, for
    the estimator's N_sat gate) and ``status`` (:data:`GPS_STATUS`).
    """

    def __init__(self, iface: MavlinkInterface, datum: GeoDatum, *,
                 message_types: Sequence[str] = GPS_TYPES, sysid: int | None = None,
                 min_fix_type: int = 2, uere: float = 1.5, sigma_yaw: float = 0.05,
                 gps_delay: float = 0.0):
        super().__init__()
        for k in message_types:
            if k not in GPS_TYPES:
                raise ValueError(f"{k!r} is not a GPS message; use {GPS_TYPES}")
        self._iface = iface
        self._datum = datum
        self._kinds = tuple(message_types)
        self._sysid = sysid
        self._min_fix = min_fix_type
        self._uere, self._sigma_yaw, self._delay = uere, sigma_yaw, gps_delay
        self._box = queue.SimpleQueue()
        for k in self._kinds:
            iface._inboxes.setdefault(k, []).append(self._box)
        n_r, n_f, n_s = len(GLOBAL_REPLY), len(GPS_FIX), len(GPS_STATUS)
        # [reply, fix, status (t_last at 'age'), last_time_usec, has_t, req_prev, t_req, pv(5)]
        self._o = (0, n_r, n_r + n_f, n_r + n_f + n_s)
        self._xi = self.DeclareDiscreteState(np.zeros(n_r + n_f + n_s + 9))
        self._req = self.DeclareVectorInputPort("request", 1)
        self._pv = self.DeclareVectorInputPort("pose_velocity", 5)
        self.DeclarePeriodicUnrestrictedUpdateEvent(iface.poll_period, 0.0,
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
        st = self._x(context)[s0:s0 + len(GPS_STATUS)].copy()
        st[1] = context.get_time() - st[1] if st[0] > 0 else math.inf
        output.SetFromVector(st)

    def _update(self, context, state):
        t = context.get_time()
        x = self._x(context).copy()
        r0, f0, s0, e0 = self._o
        connected = self._req.HasValue(context)
        req = self._req.Eval(context)[0] > 0.5 if connected else True
        rising = req and x[e0 + 2] < 0.5
        if rising:
            x[e0 + 3] = t
            if self._pv.HasValue(context):
                x[e0 + 4:e0 + 9] = self._pv.Eval(context)
        x[e0 + 2] = 1.0 if req else 0.0
        msgs = self._iface.take(self._box, self._kinds, t)
        for m in msgs:
            if self._sysid is not None and m.get_srcSystem() != self._sysid:
                continue
            g = gps_measurement(m, self._datum, uere=self._uere, sigma_yaw=self._sigma_yaw)
            st = x[s0:s0 + len(GPS_STATUS)]
            if not (-90 <= g["lat"] <= 90 and -180 <= g["lon"] <= 180):
                st[4] += 1
                continue
            if x[e0 + 1]:
                d = g["time_usec"] - x[e0]
                if d == 0:
                    st[5] += 1
                    continue
                if d < 0:
                    if -d <= RESTART_GAP_S * 1e6:
                        st[6] += 1
                        continue
                    st[7] += 1
            x[e0], x[e0 + 1] = g["time_usec"], 1.0
            st[0] += 1
            st[1] = t
            st[9:13] = g["fix_type"], g["hdop"], g["sigma_h"], float(g["has_heading"])
            valid = g["fix_type"] >= self._min_fix
            r_tt = self._sigma_yaw ** 2 if g["has_heading"] else NO_HEADING_VAR
            r_xy = g["sigma_h"] ** 2
            t_cap = t - self._delay
            x[f0:f0 + len(GPS_FIX)] = (g["x"], g["y"], g["theta"], float(valid), t_cap,
                                       self._delay, r_xy, r_xy, r_tt, g["n_sat"])
            if not valid:
                st[3] += 1
                continue
            if not req:
                st[8] += 1
                continue
            T_ss = t - x[e0 + 3] if connected else 0.0
            pv = x[e0 + 4:e0 + 9]
            x[r0:r0 + len(GLOBAL_REPLY)] = (x[r0] + 1, g["x"], g["y"], g["theta"], self._delay,
                                            T_ss, t, r_xy, r_xy, r_tt, g["n_sat"], pv[3], pv[4],
                                            pv[0], pv[1], 1.0, t_cap, 0.0, 0.0)   # T_age, T_hold: not stamped
            st[2] += 1
        state.get_mutable_discrete_state(self._xi).set_value(x)
        return EventStatus.Succeeded()


class MavlinkSetpointSubscriber(LeafSystem):
    """SET_POSITION_TARGET_LOCAL_NED from an external controller -> ``setpoint`` (:data:`SETPOINT`).

    Position targets (MAV_FRAME_LOCAL_NED) become (x, y) in W; velocity targets in a body frame
    (BODY_NED, BODY_OFFSET_NED, BODY_FRD) become the forward speed ``v`` and yaw rate ``w``
    (counter-clockwise). ``type_mask`` decides which fields are used; other frames are rejected
    and counted. Messages for another ``target_system`` are ignored.
    """

    BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED,
                   getattr(mavlink, "MAV_FRAME_BODY_FRD", 12))

    def __init__(self, iface: MavlinkInterface, datum: GeoDatum = GeoDatum(0.0, 0.0), *,
                 target_system: int | None = None):
        super().__init__()
        self._iface, self._datum, self._target = iface, datum, target_system
        self._box = iface.subscribe("SET_POSITION_TARGET_LOCAL_NED")
        self._xi = self.DeclareDiscreteState(np.zeros(len(SETPOINT)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(iface.poll_period, 0.0,
                                                    timed("read", self._update))
        self.DeclareVectorOutputPort("setpoint", len(SETPOINT), self._calc,
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})

    def _calc(self, context, output):
        x = context.get_discrete_state(self._xi).get_value().copy()
        x[1] = context.get_time() - x[1] if x[0] > 0 else math.inf
        output.SetFromVector(x)

    def _update(self, context, state):
        msgs = self._iface.take(self._box, ("SET_POSITION_TARGET_LOCAL_NED",), context.get_time())
        if not msgs:
            _keep(context, state)
            return EventStatus.DidNothing()
        x = context.get_discrete_state(self._xi).get_value().copy()
        for m in msgs:
            if self._target is not None and m.target_system not in (0, self._target):
                continue
            mask = m.type_mask
            use_pos = not (mask & 0b11)
            use_vel = not (mask & 0b11000)
            use_yaw = not (mask & 1024)
            use_rate = not (mask & 2048)
            if m.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and (use_pos or use_yaw):
                if use_pos:
                    x[2], (x[3], x[4]) = 1.0, ned_to_w(m.x, m.y, self._datum)
                if use_yaw:
                    x[8], x[9] = 1.0, yaw_ned_to_theta(m.yaw, self._datum)
            elif m.coordinate_frame in self.BODY_FRAMES and (use_vel or use_rate):
                x[5] = 1.0
                x[6] = m.vx if use_vel else 0.0
                x[7] = -m.yaw_rate if use_rate else 0.0
            else:
                x[10] += 1
                continue
            x[0] += 1
            x[1] = context.get_time()
        state.get_mutable_discrete_state(self._xi).set_value(x)
        return EventStatus.Succeeded()


# ------------------------------------------------------------------------------------------
# publishers
# ------------------------------------------------------------------------------------------
class _MavPublisher(LeafSystem):
    def __init__(self, iface: MavlinkInterface, period: float, trigger: str):
        super().__init__()
        self._iface = iface
        self.counts = {"sent": 0, "invalid": 0}
        pub = timed("write", self._publish)
        if trigger == "periodic":
            self.DeclarePeriodicPublishEvent(period, 0.0, pub)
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
                 estimator_type: int = mavlink.MAV_ESTIMATOR_TYPE_GPS_INS):
        super().__init__(iface, period, trigger)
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
                 period: float = TS, trigger: str = "periodic"):
        super().__init__(iface, period, trigger)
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
        st = self._N.PidState(integral=x[2:4].copy(), prev_error=x[4:6].copy())
        u, st, _ = self._N.pid_step(st, np.asarray(ref) / r, self._ws.Eval(context) / r, self._Ts)
        discrete_state.get_mutable_vector(self._xi).SetFromVector(
            np.concatenate([u, st.integral, st.prev_error]))
