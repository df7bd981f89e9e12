"""Timing of one global request (camera server or GPS), the quantities the robot can measure, and the
delay terms of eqs. (8.1)/(8.2) (thesis §8.1.5, L13340-13497).

::

    robot      t_req                                                      t_rx
    (NXT)        |----- d_up -----.                          .-- d_down --->|
                 |                 v                         |              |
    server                        t_srv ..... T_hold ..... t_send
    (S.S.)                          ^                        ^
    camera    t_cap ....... T_cam ..|.... w ....             |
    (C.S.)      |<------------- T_age (age when sent) ------>|
                |<---------------------- age at reception = t_rx - t_cap --->|
    robot measures: T_ss = t_rx - t_req;  server stamps: T_cam, T_hold = t_send - t_srv,
                    T_age = t_send - t_cap

Instants: the request leaves at ``t_req`` and reaches the server at ``t_srv = t_req + d_up``; the
measurement in use was captured at ``t_cap`` (the camera frame at 30 fps, or the GPS fix epoch); the
reply leaves at ``t_send`` and arrives at ``t_rx = t_send + d_down``.

Two server protocols:

* ``"latest"`` (what L13367-13371 describe: the S.S. answers at once with the latest C.S. message):
  ``t_send = t_srv``; ``t_cap`` is the newest frame whose processing finished by ``t_srv``
  (``t_cap + T_cam <= t_srv``); so ``T_hold = 0``, ``T_age = T_cam + w`` with ``w`` the time the
  result waited (0 .. one frame period) and ``T_ss = d_up + d_down``.
* ``"on_request"`` (what (8.1)'s stated assumption needs: L_GM taken when the S.S. receives the
  request): the first frame at or after ``t_srv`` is captured and processed, ``t_send = t_cap + T_cam``;
  ``T_hold = T_age = T_cam`` (+ the wait for the frame) and ``T_ss = d_up + d_down + T_hold``.

What the equations mean on this diagram, with a symmetric link ``d_up = d_down = d``:

* (8.1) ``dT = T_cam + (T_ss - T_cam)/2`` is meant as the measurement's age at reception
  ``t_rx - t_cap``, to move the fix to now;
* (8.2) ``dT = (T_ss - T_cam)/2`` is meant as ``t_cap - t_req``, to move the estimate stored at the
  event to the capture instant.

Both are exact iff ``T_ss = 2 d + T_cam``, i.e. the ``on_request`` protocol with a frame right at
``t_srv``. Under ``latest``, ``T_ss = 2 d`` and (8.1) under-estimates the age by ``T_cam/2 + w``
while (8.2) over-estimates ``t_cap - t_req`` by the same amount (T_cam = 50 ms, mean w = 17 ms at
30 fps, 0.14 m/s: 6 mm per fix). The general form, exact for both protocols when the server stamps
``T_hold`` and ``T_age``: ``d = (T_ss - T_hold)/2``, age at reception ``= T_age + d``, ``t_cap - t_req
= d + T_hold - T_age`` (:func:`age_at_reception`, :func:`capture_after_request`); the thesis's
(8.1)/(8.2) are its special case ``T_hold = T_age = T_cam``. What no formula removes is the link's
asymmetry: the error is ``(d_down - d_up)/2``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RequestTiming", "camera_request", "gps_request", "age_at_reception",
           "capture_after_request", "thesis_age", "thesis_capture_after_request", "PoseHistory",
           "ring_size", "ring_push", "ring_at"]

PROTOCOLS = ("latest", "on_request")


@dataclass(frozen=True)
class RequestTiming:
    """The instants of one request/reply and the processing time of the measurement used."""
    t_req: float
    t_srv: float
    t_cap: float
    t_send: float
    t_rx: float
    T_cam: float = 0.0

    @property
    def d_up(self) -> float:
        return self.t_srv - self.t_req

    @property
    def d_down(self) -> float:
        return self.t_rx - self.t_send

    @property
    def T_ss(self) -> float:
        """Round trip the robot measures with its own timer."""
        return self.t_rx - self.t_req

    @property
    def T_hold(self) -> float:
        """How long the server held the request (stamped by the server)."""
        return self.t_send - self.t_srv

    @property
    def T_age(self) -> float:
        """Age of the measurement when the reply leaves (stamped by the server)."""
        return self.t_send - self.t_cap

    @property
    def age(self) -> float:
        """True age at reception, ``t_rx - t_cap``."""
        return self.t_rx - self.t_cap


def _check_delays(d_up, d_down, T_cam):
    for name, v in (("d_up", d_up), ("d_down", d_down), ("T_cam", T_cam)):
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v}")


def camera_request(t_req: float, d_up: float, d_down: float, fps: float = 30.0, T_cam: float = 0.05,
                   protocol: str = "latest") -> RequestTiming:
    """Timing of a camera request; frames are captured at ``k / fps`` and each takes ``T_cam``."""
    _check_delays(d_up, d_down, T_cam)
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol = {protocol!r} is not allowed; allowed: {', '.join(PROTOCOLS)}")
    t_srv = t_req + d_up
    if protocol == "latest":
        k = math.floor((t_srv - T_cam) * fps + 1e-9)
        t_cap = k / fps
        t_send = t_srv
    else:
        k = math.ceil(t_srv * fps - 1e-9)
        t_cap = k / fps
        t_send = t_cap + T_cam
    return RequestTiming(t_req, t_srv, t_cap, t_send, t_send + d_down, T_cam)


def gps_request(t_req: float, d_up: float, d_down: float, rate: float = 4.0,
                T_fix: float = 0.0) -> RequestTiming:
    """A GPS (IGEPv2) request: the reply carries the latest fix epoch ``j / rate`` available by
    ``t_srv`` (the receiver needs ``T_fix`` to output it); answered at once."""
    _check_delays(d_up, d_down, T_fix)
    t_srv = t_req + d_up
    j = math.floor((t_srv - T_fix) * rate + 1e-9)
    return RequestTiming(t_req, t_srv, j / rate, t_srv, t_srv + d_down, T_fix)


def age_at_reception(T_ss: float, T_age: float, T_hold: float = 0.0) -> float:
    """Measurement age at reception the robot can compute: ``T_age + (T_ss - T_hold)/2``."""
    return T_age + 0.5 * (T_ss - T_hold)


def capture_after_request(T_ss: float, T_age: float, T_hold: float = 0.0) -> float:
    """``t_cap - t_req`` the robot can compute: ``(T_ss - T_hold)/2 + T_hold - T_age``."""
    return 0.5 * (T_ss - T_hold) + T_hold - T_age


def thesis_age(T_cam: float, T_ss: float) -> float:
    """(8.1)'s dT, meant as the age at reception."""
    return T_cam + 0.5 * (T_ss - T_cam)


def thesis_capture_after_request(T_cam: float, T_ss: float) -> float:
    """(8.2)'s dT, meant as ``t_cap - t_req``."""
    return 0.5 * (T_ss - T_cam)


def ring_size(capacity: int, dim: int = 3) -> int:
    """Length of a flat pose ring: ``[head, count, t(capacity), pose(capacity * dim)]``."""
    return 2 + int(capacity) * (1 + int(dim))


def ring_push(buf: np.ndarray, t: float, pose, dim: int = 3) -> None:
    """Append ``(t, pose)`` to the flat ring ``buf`` in place (same ``t`` overwrites; an earlier
    ``t`` starts the ring over)."""
    cap = (buf.shape[0] - 2) // (1 + dim)
    head, count = int(buf[0]), int(buf[1])
    ts = buf[2:2 + cap]
    ps = buf[2 + cap:].reshape(cap, dim)
    if count and t <= ts[head]:
        if t == ts[head]:
            ps[head] = pose
            return
        count = 0
    head = (head + 1) % cap if count else 0
    ts[head] = t
    ps[head] = pose
    buf[0], buf[1] = head, min(count + 1, cap)


def ring_at(buf: np.ndarray, t: float, dim: int = 3, angle_index=2):
    """Pose at ``t`` interpolated from the flat ring, or None outside its span / for a non-finite t."""
    cap = (buf.shape[0] - 2) // (1 + dim)
    head, count = int(buf[0]), int(buf[1])
    if not count or not math.isfinite(t):
        return None
    ts = buf[2:2 + cap]
    ps = buf[2 + cap:].reshape(cap, dim)
    oldest = (head - count + 1) % cap
    if t < ts[oldest] - 1e-9 or t > ts[head] + 1e-9:
        return None
    r = 0
    i = head
    while r < count - 1 and ts[i] > t + 1e-12:
        r += 1
        i = (head - r) % cap
    if r == 0:
        return ps[i].copy()
    j = (i + 1) % cap
    a = (t - ts[i]) / (ts[j] - ts[i])
    p = ps[i] + a * (ps[j] - ps[i])
    if angle_index is not None:
        k = angle_index
        d = (ps[j, k] - ps[i, k] + math.pi) % (2.0 * math.pi) - math.pi
        p[k] = ps[i, k] + a * d
    return p


class PoseHistory:
    """Ring buffer of ``(t, pose)`` so a sensor can see the pose at its capture instant.

    :meth:`at` interpolates linearly between the stored samples (theta along the shorter arc);
    outside the stored span it returns None (the caller counts it). The storage is one flat vector
    (:func:`ring_size`), so a LeafSystem can keep it in its discrete state."""

    def __init__(self, capacity: int, dim: int = 3, angle_index: int = 2):
        if int(capacity) < 2:
            raise ValueError("capacity must be >= 2")
        self.capacity = int(capacity)
        self.dim = int(dim)
        self.angle_index = angle_index
        self.buf = np.zeros(ring_size(capacity, dim))

    def __len__(self):
        return int(self.buf[1])

    def push(self, t: float, pose) -> None:
        ring_push(self.buf, float(t), pose, self.dim)

    def span(self):
        cap, head, count = self.capacity, int(self.buf[0]), int(self.buf[1])
        if not count:
            return (math.nan, math.nan)
        ts = self.buf[2:2 + cap]
        return (float(ts[(head - count + 1) % cap]), float(ts[head]))

    def at(self, t: float):
        """Pose at ``t`` or None if ``t`` is outside the stored span (or not finite)."""
        return ring_at(self.buf, float(t), self.dim, self.angle_index)
