"""The request/reply link between the robot and its global sensor (camera server or IGEPv2 + GPS).

This link samples its ``measurement`` input when the request is *sent* (the reply then carries a pose
that is ``T_ss`` old at reception whatever the sensor's own timing). The simulation uses
:class:`~evloc_drake.systems.timed_link.TimedGlobalLink`, which samples the sensor at its capture
instant; this one stays for measurements produced outside (tests, replays) and leaves the server's
stamps ``T_age``/``T_hold`` at 0 ("not stamped": the filter then uses (8.1)'s age).

Timing model (thesis Ch. 8, L13340-13403): on a request the robot stores its global velocity and
pose and starts a timer; the request travels one way in ``d_up``; the server answers at once with
the latest processed measurement (pose, T_cam); the reply travels back in ``d_down``. The robot
measures the round trip T_ss = d_up + d_down. Each one-way delay is
``latency + |N(0, jitter)| + bytes * 8 / bitrate``. A request or reply may be lost (probability
``loss``); the robot then gives up after ``timeout`` and may ask again. One request is outstanding
at a time.

The link's output ``global_reply`` is the vector laid out by :data:`~evloc_drake.systems.ports.REPLY`. ``seq`` grows by one
per delivered reply; a filter applies each sequence number once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.layouts import Layout
from evloc_drake.models.noise import NoiseStream
from evloc_drake.systems.ports import (CAMERA_FRAME, GPS_FIX, LINK_STATS, MEASUREMENT, POSE_VELOCITY, REPLY,
                                       REPLY_FIELDS, REPLY_SIZE)

__all__ = ["GlobalSensorLink", "LinkTiming", "MeasurementLayout", "REPLY", "REPLY_FIELDS", "REPLY_SIZE",
           "LINK_STATS", "MEASUREMENT", "MEASUREMENT_SIZE", "REQUEST_BYTES", "REPLY_BYTES"]

_POSE = REPLY.span("x", "theta")
_R_DIAG = REPLY.span("R_xx", "R_tt")


@dataclass(frozen=True)
class MeasurementLayout:
    """Where the link finds each field in a global sensor's output vector (index, or None if absent).

    Absent ``valid`` means always valid; absent covariance entries mean "use the filter's R_p".
    """
    size: int
    x: int = 0
    y: int = 1
    theta: int = 2
    valid: int = None
    t_capture: int = None
    T_proc: int = None
    R: tuple = None
    n_sat: int = None

    @staticmethod
    def from_layout(layout: Layout, **renames):
        """The link's view of a sensor output laid out by ``layout``: each link field found under its own
        name, or under the name ``renames`` gives it (``T_proc="T_cam"``); absent fields are None."""
        def at(name):
            name = renames.get(name, name)
            return getattr(layout, name) if name in layout.fields else None
        R = (at("R_xx"), at("R_yy"), at("R_tt"))
        return MeasurementLayout(size=layout.size, x=at("x"), y=at("y"), theta=at("theta"), valid=at("valid"),
                                 t_capture=at("t_capture"), T_proc=at("T_proc"),
                                 R=None if None in R else R, n_sat=at("n_sat"))

    @staticmethod
    def camera():
        """:class:`~evloc_drake.systems.sensors.OverheadCamera` ``frame`` (:data:`~.ports.CAMERA_FRAME`)."""
        return MeasurementLayout.from_layout(CAMERA_FRAME, T_proc="T_cam", t_capture="t_frame")

    @staticmethod
    def gps():
        """:class:`~evloc_drake.systems.sensors.Gps` ``fix`` (:data:`~.ports.GPS_FIX`)."""
        return MeasurementLayout.from_layout(GPS_FIX, t_capture="t_fix")

    @staticmethod
    def generic():
        """:data:`~.ports.MEASUREMENT` (bridge and tests)."""
        return MeasurementLayout.from_layout(MEASUREMENT)


MEASUREMENT_SIZE = MEASUREMENT.size

REQUEST_BYTES = 8          # header (id, seq) + opcode
REPLY_BYTES = 8 + 4 * 4    # header + x, y, theta, T_cam as float32


@dataclass(frozen=True)
class LinkTiming:
    latency: float = 0.025
    jitter: float = 0.01
    loss: float = 0.0
    bitrate: float = 115200.0
    timeout: float = 1.0

    @staticmethod
    def preset(kind: str, **overrides):
        """Bluetooth (NXT <-> supervision server) or USB (NXT <-> IGEPv2) defaults."""
        base = {"bluetooth": dict(latency=0.025, jitter=0.01, bitrate=115200.0),
                "usb": dict(latency=0.002, jitter=0.001, bitrate=1.2e7)}
        if kind not in base:
            raise ValueError(f"link kind = {kind!r} is not allowed; allowed: bluetooth, usb")
        params = dict(base[kind])
        params.update({k: v for k, v in overrides.items() if v is not None})
        return LinkTiming(**params)

    def one_way(self, nbytes: int, normal: float) -> float:
        return self.latency + abs(normal) * self.jitter + nbytes * 8.0 / self.bitrate


def _uniform_from_normal(n: float) -> float:
    return 0.5 * (1.0 + math.erf(n / math.sqrt(2.0)))


#: the link's bookkeeping state: the request in flight and the counters behind ``link_stats``
LINK_STATE = Layout("LinkState", ("pending", "t_request", "t_arrival", "lost", "requests", "lost_count",
                                  "delivered", "bytes", "invalid"))
_STATE = LINK_STATE
#: ``link_stats`` slot <- state slot
_STATS_FROM_STATE = [getattr(_STATE, f) for f in ("requests", "lost_count", "delivered", "bytes", "invalid", "pending")]
assert len(_STATS_FROM_STATE) == LINK_STATS.size


class GlobalSensorLink(LeafSystem):
    """Request/reply link with delay, jitter, loss and payload-dependent time.

    Inputs: ``request`` (1), ``measurement`` (``layout.size``, sampled lazily when a request
    reaches the server), ``pose_velocity`` (5: the robot's x, y, theta, vx_W, vy_W at request time).
    Outputs: ``global_reply`` (:data:`~.ports.REPLY`), ``link_stats`` (:data:`~.ports.LINK_STATS`:
    requests, lost, delivered, bytes, invalid replies, outstanding).
    """

    def __init__(self, timing: LinkTiming, seed: int, Ts: float = 0.05, layout: MeasurementLayout = None):
        super().__init__()
        self.timing = timing
        self.layout = layout or MeasurementLayout.generic()
        self.Ts = float(Ts)
        self._noise = NoiseStream(int(seed), 3)
        self._req = self.DeclareVectorInputPort("request", 1)
        self._meas = self.DeclareVectorInputPort("measurement", self.layout.size)
        self._pv = self.DeclareVectorInputPort("pose_velocity", POSE_VELOCITY.size)
        self._i_state = int(self.DeclareDiscreteState(LINK_STATE.size))
        self._i_pending = int(self.DeclareDiscreteState(REPLY.size))      # reply in flight
        self._i_delivered = int(self.DeclareDiscreteState(REPLY.size))    # last delivered reply
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)
        self.DeclareVectorOutputPort("global_reply", REPLY.size, self._calc_reply,
                                     prerequisites_of_calc={self.time_ticket(), self.xd_ticket()})
        self.DeclareVectorOutputPort("link_stats", LINK_STATS.size, self._calc_stats,
                                     prerequisites_of_calc={self.xd_ticket()})

    @staticmethod
    def _arrived(s, t):
        return s[_STATE.pending] > 0.5 and s[_STATE.lost] < 0.5 and t >= s[_STATE.t_arrival] - 1e-9

    def _arriving_reply(self, context):
        """The reply in flight, numbered one past the last delivered one."""
        reply = context.get_discrete_state(self._i_pending).get_value().copy()
        reply[REPLY.seq] = context.get_discrete_state(self._i_delivered).GetAtIndex(REPLY.seq) + 1.0
        return reply

    def _calc_reply(self, context, out):
        s = context.get_discrete_state(self._i_state).get_value()
        if self._arrived(s, context.get_time()):
            out.SetFromVector(self._arriving_reply(context))
        else:
            out.SetFromVector(context.get_discrete_state(self._i_delivered).get_value())

    def _calc_stats(self, context, out):
        s = context.get_discrete_state(self._i_state).get_value()
        out.SetFromVector(s[_STATS_FROM_STATE])

    def _update(self, context, xd):
        t = context.get_time()
        s = context.get_discrete_state(self._i_state).get_value().copy()
        delivered = self._arrived(s, t)
        if delivered:
            reply = self._arriving_reply(context)
            xd.get_mutable_vector(self._i_delivered).SetFromVector(reply)
            s[_STATE.pending] = 0.0
            s[_STATE.delivered] += 1.0
            s[_STATE.bytes] += REPLY_BYTES
            if reply[REPLY.valid] < 0.5:
                s[_STATE.invalid] += 1.0
        elif s[_STATE.pending] > 0.5 and s[_STATE.lost] > 0.5 and t >= s[_STATE.t_request] + self.timing.timeout - 1e-9:
            s[_STATE.pending] = 0.0
            s[_STATE.lost_count] += 1.0
        # the robot applies a reply before it judges the event again: no new request in the same tick
        if not delivered and s[_STATE.pending] < 0.5 and self._req.Eval(context)[0] > 0.5:
            self._start_request(context, xd, s, t)
        xd.get_mutable_vector(self._i_state).SetFromVector(s)

    def _start_request(self, context, xd, s, t):
        k = int(s[_STATE.requests])
        n = self._noise.normal(k)
        d_up = self.timing.one_way(REQUEST_BYTES, n[0])
        d_down = self.timing.one_way(REPLY_BYTES, n[1])
        lost = _uniform_from_normal(n[2]) < self.timing.loss
        m = self._meas.Eval(context)
        L = self.layout
        pv = self._pv.Eval(context)
        reply = np.zeros(REPLY.size)
        pose = (m[L.x], m[L.y], m[L.theta])
        reply[_POSE] = pose
        reply[REPLY.T_cam] = m[L.T_proc] if L.T_proc is not None else 0.0
        reply[REPLY.T_ss] = d_up + d_down
        reply[REPLY.t_reply] = t + d_up + d_down
        if L.R is not None:
            reply[_R_DIAG] = (m[L.R[0]], m[L.R[1]], m[L.R[2]])
        reply[REPLY.n_sat] = m[L.n_sat] if L.n_sat is not None else 0.0
        valid = (m[L.valid] > 0.5) if L.valid is not None else True
        reply[REPLY.vx_e] = pv[POSE_VELOCITY.vx_W]
        reply[REPLY.vy_e] = pv[POSE_VELOCITY.vy_W]
        reply[REPLY.x_ev] = pv[POSE_VELOCITY.x]
        reply[REPLY.y_ev] = pv[POSE_VELOCITY.y]
        reply[REPLY.t_capture] = m[L.t_capture] if L.t_capture is not None else t
        reply[REPLY.valid] = 1.0 if (valid and np.all(np.isfinite(pose))) else 0.0
        xd.get_mutable_vector(self._i_pending).SetFromVector(reply)
        s[_STATE.pending] = 1.0
        s[_STATE.t_request] = t
        s[_STATE.t_arrival] = t + d_up + d_down
        s[_STATE.lost] = 1.0 if lost else 0.0
        s[_STATE.requests] += 1.0
        s[_STATE.bytes] += REQUEST_BYTES
