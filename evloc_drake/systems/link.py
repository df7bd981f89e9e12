"""The request/reply link between the robot and its global sensor (camera server or IGEPv2 + GPS).

Timing model (thesis Ch. 8, L13340-13403): on a request the robot stores its global velocity and
pose and starts a timer; the request travels one way in ``d_up``; the server answers at once with
the latest processed measurement (pose, T_cam); the reply travels back in ``d_down``. The robot
measures the round trip T_ss = d_up + d_down. Each one-way delay is
``latency + |N(0, jitter)| + bytes * 8 / bitrate``. A request or reply may be lost (probability
``loss``); the robot then gives up after ``timeout`` and may ask again. One request is outstanding
at a time.

The link's output ``global_reply`` is the vector laid out by :data:`REPLY_FIELDS`. ``seq`` grows by one
per delivered reply; a filter applies each sequence number once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.models.noise import NoiseStream

REPLY_FIELDS = ("seq", "x", "y", "theta", "T_cam", "T_ss", "t_reply", "R_xx", "R_yy", "R_tt", "n_sat",
                "vx_e", "vy_e", "x_ev", "y_ev", "valid", "t_capture")
REPLY_SIZE = len(REPLY_FIELDS)
RI = {name: i for i, name in enumerate(REPLY_FIELDS)}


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
    def camera():
        """:class:`~evloc_drake.systems.sensors.OverheadCamera` ``frame`` = [x, y, theta, T_cam, k, t_frame]."""
        return MeasurementLayout(size=6, T_proc=3, t_capture=5)

    @staticmethod
    def gps():
        """:class:`~evloc_drake.systems.sensors.Gps` ``fix`` = [x, y, theta, n_sat, valid, R_xx, R_yy, R_tt, t_fix]."""
        return MeasurementLayout(size=9, n_sat=3, valid=4, R=(5, 6, 7), t_capture=8)

    @staticmethod
    def generic():
        """[x, y, theta, valid, t_capture, T_proc, R_xx, R_yy, R_tt, n_sat] (bridge and tests)."""
        return MeasurementLayout(size=10, valid=3, t_capture=4, T_proc=5, R=(6, 7, 8), n_sat=9)


MEASUREMENT_SIZE = 10   # size of MeasurementLayout.generic()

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


# discrete state layout
_S_PENDING, _S_T_REQ, _S_T_ARR, _S_LOST, _S_NREQ, _S_NLOST, _S_NDELIV, _S_BYTES, _S_NINVALID = range(9)
_S_SIZE = 9


class GlobalSensorLink(LeafSystem):
    """Request/reply link with delay, jitter, loss and payload-dependent time.

    Inputs: ``request`` (1), ``measurement`` (:data:`MEASUREMENT_SIZE`, sampled lazily when a request
    reaches the server), ``pose_velocity`` (5: the robot's x, y, theta, vx_W, vy_W at request time).
    Outputs: ``global_reply`` (:data:`REPLY_SIZE`), ``link_stats`` = [requests, lost, delivered, bytes,
    invalid replies, outstanding].
    """

    def __init__(self, timing: LinkTiming, seed: int, Ts: float = 0.05, layout: MeasurementLayout = None):
        super().__init__()
        self.timing = timing
        self.layout = layout or MeasurementLayout.generic()
        self.Ts = float(Ts)
        self._noise = NoiseStream(int(seed), 3)
        self._req = self.DeclareVectorInputPort("request", 1)
        self._meas = self.DeclareVectorInputPort("measurement", self.layout.size)
        self._pv = self.DeclareVectorInputPort("pose_velocity", 5)
        self._s = self.DeclareDiscreteState(_S_SIZE)
        self._pending = self.DeclareDiscreteState(REPLY_SIZE)      # reply in flight
        self._delivered = self.DeclareDiscreteState(REPLY_SIZE)    # last delivered reply
        self.DeclarePeriodicDiscreteUpdateEvent(self.Ts, 0.0, self._update)
        self.DeclareVectorOutputPort("global_reply", REPLY_SIZE, self._calc_reply,
                                     prerequisites_of_calc={self.time_ticket(), self.xd_ticket()})
        self.DeclareVectorOutputPort("link_stats", 6, self._calc_stats,
                                     prerequisites_of_calc={self.xd_ticket()})

    def _arrived(self, s, t):
        return s[_S_PENDING] > 0.5 and s[_S_LOST] < 0.5 and t >= s[_S_T_ARR] - 1e-9

    def _calc_reply(self, context, out):
        s = context.get_discrete_state(0).get_value()
        if self._arrived(s, context.get_time()):
            reply = context.get_discrete_state(1).get_value().copy()
            reply[RI["seq"]] = context.get_discrete_state(2).GetAtIndex(RI["seq"]) + 1.0
            out.SetFromVector(reply)
        else:
            out.SetFromVector(context.get_discrete_state(2).get_value())

    def _calc_stats(self, context, out):
        s = context.get_discrete_state(0).get_value()
        out.SetFromVector([s[_S_NREQ], s[_S_NLOST], s[_S_NDELIV], s[_S_BYTES], s[_S_NINVALID], s[_S_PENDING]])

    def _update(self, context, xd):
        t = context.get_time()
        s = context.get_discrete_state(0).get_value().copy()
        delivered = self._arrived(s, t)
        if delivered:
            reply = context.get_discrete_state(1).get_value().copy()
            reply[RI["seq"]] = context.get_discrete_state(2).GetAtIndex(RI["seq"]) + 1.0
            xd.get_mutable_vector(2).SetFromVector(reply)
            s[_S_PENDING] = 0.0
            s[_S_NDELIV] += 1.0
            s[_S_BYTES] += REPLY_BYTES
            if reply[RI["valid"]] < 0.5:
                s[_S_NINVALID] += 1.0
        elif s[_S_PENDING] > 0.5 and s[_S_LOST] > 0.5 and t >= s[_S_T_REQ] + self.timing.timeout - 1e-9:
            s[_S_PENDING] = 0.0
            s[_S_NLOST] += 1.0
        # the robot applies a reply before it judges the event again: no new request in the same tick
        if not delivered and s[_S_PENDING] < 0.5 and self._req.Eval(context)[0] > 0.5:
            self._start_request(context, xd, s, t)
        xd.get_mutable_vector(0).SetFromVector(s)

    def _start_request(self, context, xd, s, t):
        k = int(s[_S_NREQ])
        n = self._noise.normal(k)
        d_up = self.timing.one_way(REQUEST_BYTES, n[0])
        d_down = self.timing.one_way(REPLY_BYTES, n[1])
        lost = _uniform_from_normal(n[2]) < self.timing.loss
        m = self._meas.Eval(context)
        L = self.layout
        pv = self._pv.Eval(context)
        reply = np.zeros(REPLY_SIZE)
        pose = (m[L.x], m[L.y], m[L.theta])
        reply[RI["x"]:RI["theta"] + 1] = pose
        reply[RI["T_cam"]] = m[L.T_proc] if L.T_proc is not None else 0.0
        reply[RI["T_ss"]] = d_up + d_down
        reply[RI["t_reply"]] = t + d_up + d_down
        if L.R is not None:
            reply[RI["R_xx"]:RI["R_tt"] + 1] = (m[L.R[0]], m[L.R[1]], m[L.R[2]])
        reply[RI["n_sat"]] = m[L.n_sat] if L.n_sat is not None else 0.0
        valid = (m[L.valid] > 0.5) if L.valid is not None else True
        reply[RI["vx_e"]] = pv[3]
        reply[RI["vy_e"]] = pv[4]
        reply[RI["x_ev"]] = pv[0]
        reply[RI["y_ev"]] = pv[1]
        reply[RI["t_capture"]] = m[L.t_capture] if L.t_capture is not None else t
        reply[RI["valid"]] = 1.0 if (valid and np.all(np.isfinite(pose))) else 0.0
        xd.get_mutable_vector(1).SetFromVector(reply)
        s[_S_PENDING] = 1.0
        s[_S_T_REQ] = t
        s[_S_T_ARR] = t + d_up + d_down
        s[_S_LOST] = 1.0 if lost else 0.0
        s[_S_NREQ] += 1.0
        s[_S_BYTES] += REQUEST_BYTES
