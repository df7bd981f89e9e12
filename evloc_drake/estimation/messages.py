"""Wire format, validation and accounting of the cooperative-localization messages (thesis §7.1.2).

The thesis transmits i_T = (pose L_T, covariance P_T,p, relative measurement M_T,r if the peer is in
D_r, global-frame velocities, time needed to answer) over JADE/FIPA-ACL and counts bandwidth only in
messages (sent + received, principle 12).  Here the content is packed with :mod:`struct` so that byte
counts are real.  Layout (little endian, :data:`WIRE_FORMAT`, :data:`WIRE_SIZE` = 79 bytes):

====== ======= ===========================================================
field  type    meaning
====== ======= ===========================================================
ver    u8      format version (:data:`VERSION`)
kind   u8      REQUEST (initiates an exchange, carries i_T) / REPLY / PUSH (altruistic, principle 8)
sender u16     robot id M_j
recv   u16     addressee
seq    u32     per-sender sequence number (increments on every message it sends)
stamp  f64     time the pose refers to [s]
reply  f32     time the sender needed to answer (request arrival -> send) [s]
pose   3 f32   x, y, theta
cov    6 f32   P_xx, P_xy, P_xt, P_yy, P_yt, P_tt (upper triangle of the 3x3 pose covariance)
vel    3 f32   x_dot, y_dot, theta_dot in the world frame
flags  u8      bit 0: the relative measurement below is valid
rho    f32     sender's range to the addressee (M_T,r)
phi    f32     sender's bearing to the addressee, sender frame
====== ======= ===========================================================

float32 keeps positions to ~1e-5 m over a 100 m arena, well below any sensor noise.

:class:`MessageValidator` refuses bad input with a reason code and counts it: undecodable bytes, NaN/inf
anywhere, an unknown sender, a message addressed to someone else, a duplicated or stale sequence
number, an old stamp, a non-positive-semidefinite covariance, a relative measurement beyond the
sender's detection range D_r.  :class:`MessageLog` keeps every message sent and received with time and
peer (principle 12) and the per-robot counters.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Dict, Iterable, List, Optional

import numpy as np

VERSION = 1
WIRE_FORMAT = "<BBHHIdf3f6f3fBff"
WIRE_SIZE = struct.calcsize(WIRE_FORMAT)
_STRUCT = struct.Struct(WIRE_FORMAT)

REQUEST = 1
REPLY = 2
PUSH = 3
_KINDS = (REQUEST, REPLY, PUSH)

_TRIU = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


class Reason(IntEnum):
    """Why a message was accepted or refused."""

    OK = 0
    BAD_FORMAT = 1        # wrong length, version or kind
    NAN = 2               # NaN/inf in any float field
    UNKNOWN_SENDER = 3
    WRONG_RECEIVER = 4
    DUPLICATE = 5         # same seq as the last accepted from this sender
    STALE = 6             # older seq, or stamp older than max_age
    BAD_COVARIANCE = 7    # covariance not positive semidefinite
    OUT_OF_RANGE = 8      # relative measurement beyond the sender's D_r (or negative range)


@dataclass
class CoopMessage:
    kind: int
    sender: int
    receiver: int
    seq: int
    stamp: float
    pose: np.ndarray
    P: np.ndarray
    v_global: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rho: float = math.nan
    phi: float = math.nan
    reply_time: float = 0.0

    @property
    def has_relative(self) -> bool:
        return not (math.isnan(self.rho) and math.isnan(self.phi))

    def to_info(self):
        """The receiver's view, as :class:`evloc_drake.estimation.cooperative.NeighbourInfo`."""
        from evloc_drake.estimation.cooperative import NeighbourInfo
        return NeighbourInfo(self.sender, np.asarray(self.pose, float), np.asarray(self.P, float),
                             rho_nb=self.rho, phi_nb=self.phi, v_global=np.asarray(self.v_global, float),
                             stamp=self.stamp, reply_time=self.reply_time)


def encode(m: CoopMessage) -> bytes:
    """Pack a message into :data:`WIRE_SIZE` bytes (the 6 unique covariance entries only)."""
    P = np.asarray(m.P, dtype=float)
    has = 1 if m.has_relative else 0
    return _STRUCT.pack(VERSION, int(m.kind), int(m.sender), int(m.receiver), int(m.seq) & 0xFFFFFFFF,
                        float(m.stamp), float(m.reply_time),
                        *(float(v) for v in np.asarray(m.pose, dtype=float)),
                        *(float(P[i, j]) for i, j in _TRIU),
                        *(float(v) for v in np.asarray(m.v_global, dtype=float)),
                        has, float(m.rho) if has else 0.0, float(m.phi) if has else 0.0)


def decode(b: bytes) -> CoopMessage:
    """Unpack; raises ``ValueError`` on a wrong length, version or kind."""
    if len(b) != WIRE_SIZE:
        raise ValueError(f"message of {len(b)} bytes, expected {WIRE_SIZE}")
    f = _STRUCT.unpack(b)
    ver, kind, snd, rcv, seq, stamp, reply = f[:7]
    if ver != VERSION or kind not in _KINDS:
        raise ValueError(f"bad version {ver} or kind {kind}")
    pose = np.array(f[7:10])
    c = f[10:16]
    P = np.array([[c[0], c[1], c[2]], [c[1], c[3], c[4]], [c[2], c[4], c[5]]])
    vel = np.array(f[16:19])
    has, rho, phi = f[19:22]
    if not has & 1:
        rho = phi = math.nan
    return CoopMessage(kind, snd, rcv, seq, stamp, pose, P, vel, rho, phi, reply)


def _psd(P) -> bool:
    if P[0, 0] < 0 or P[1, 1] < 0 or P[2, 2] < 0:
        return False
    try:
        return bool(np.linalg.eigvalsh(P)[0] >= -1e-9 * max(1.0, float(np.trace(P))))
    except np.linalg.LinAlgError:
        return False


class MessageValidator:
    """Receiver-side checks for one robot.  ``check`` returns ``(Reason, message or None)`` and counts.

    ``known``: ids of the group members; ``detection_range``: D_r per sender id (or a float for all);
    ``max_age``: the oldest acceptable stamp relative to ``now`` (inf = no check).
    """

    def __init__(self, own_id: int, known: Iterable[int], detection_range=math.inf, max_age=math.inf):
        self.own_id = int(own_id)
        self.known = set(int(k) for k in known)
        self.detection_range = detection_range
        self.max_age = float(max_age)
        self.last_seq: Dict[int, int] = {}
        self.counts: Dict[Reason, int] = {r: 0 for r in Reason}

    def _dr(self, sender):
        if isinstance(self.detection_range, dict):
            return self.detection_range.get(sender, math.inf)
        return float(self.detection_range)

    def _reason(self, raw, now):
        if isinstance(raw, (bytes, bytearray, memoryview)):
            try:
                m = decode(bytes(raw))
            except (ValueError, struct.error):
                return Reason.BAD_FORMAT, None
        else:
            m = raw
        floats = [m.stamp, m.reply_time, *np.ravel(m.pose), *np.ravel(m.P), *np.ravel(m.v_global)]
        if m.has_relative:
            floats += [m.rho, m.phi]
        if not all(math.isfinite(v) for v in floats):
            return Reason.NAN, m
        if m.sender not in self.known or m.sender == self.own_id:
            return Reason.UNKNOWN_SENDER, m
        if m.receiver != self.own_id:
            return Reason.WRONG_RECEIVER, m
        last = self.last_seq.get(m.sender)
        if last is not None:
            if m.seq == last:
                return Reason.DUPLICATE, m
            if m.seq < last:
                return Reason.STALE, m
        if now - m.stamp > self.max_age:
            return Reason.STALE, m
        if not _psd(np.asarray(m.P, dtype=float)):
            return Reason.BAD_COVARIANCE, m
        if m.has_relative and not (0.0 <= m.rho <= self._dr(m.sender)):
            return Reason.OUT_OF_RANGE, m
        return Reason.OK, m

    def check(self, raw, now: float):
        r, m = self._reason(raw, now)
        self.counts[r] += 1
        if r == Reason.OK:
            self.last_seq[m.sender] = m.seq
            return r, m
        return r, None

    @property
    def refused(self) -> int:
        return sum(v for k, v in self.counts.items() if k != Reason.OK)


@dataclass
class LogEntry:
    t: float
    robot: int
    direction: str   # "tx" or "rx"
    peer: int
    kind: int
    nbytes: int
    reason: int = 0  # for rx: the validator's Reason


class MessageLog:
    """Every message sent and received, with time and peer (principle 12), plus counters.

    The thesis's per-robot count is sent + received; the group total of Table 11.1 is the sum of the
    per-robot counts (so every delivered message counts twice).  ``unique_sent`` is the number of
    distinct transmissions.
    """

    def __init__(self, robots: Iterable[int], keep_entries: bool = True):
        ids = list(robots)
        self.keep_entries = keep_entries
        self.entries: List[LogEntry] = []
        self.sent = {i: 0 for i in ids}
        self.received = {i: 0 for i in ids}
        self.refused = {i: 0 for i in ids}
        self.bytes_sent = {i: 0 for i in ids}
        self.bytes_received = {i: 0 for i in ids}
        self.lost = 0

    def tx(self, t, robot, peer, kind, nbytes=WIRE_SIZE):
        self.sent[robot] += 1
        self.bytes_sent[robot] += nbytes
        if self.keep_entries:
            self.entries.append(LogEntry(t, robot, "tx", peer, kind, nbytes))

    def rx(self, t, robot, peer, kind, nbytes=WIRE_SIZE, reason=Reason.OK):
        self.received[robot] += 1
        self.bytes_received[robot] += nbytes
        if reason != Reason.OK:
            self.refused[robot] += 1
        if self.keep_entries:
            self.entries.append(LogEntry(t, robot, "rx", peer, kind, nbytes, int(reason)))

    def messages(self, robot) -> int:
        """Thesis count for one robot: sent + received."""
        return self.sent[robot] + self.received[robot]

    @property
    def total_messages(self) -> int:
        return sum(self.messages(i) for i in self.sent)

    @property
    def unique_sent(self) -> int:
        return sum(self.sent.values())

    @property
    def total_bytes(self) -> int:
        """Bytes put on the medium (each transmission once)."""
        return sum(self.bytes_sent.values())
