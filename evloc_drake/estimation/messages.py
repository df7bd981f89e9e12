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
anywhere, finite but implausible fields (a pose beyond ``max_position``, a speed beyond ``max_speed``, a
negative or huge reply time), an unknown sender, a message addressed to someone else, a duplicated,
stale or far-jumping sequence number, a stamp outside the window of now, a covariance that is not
positive semidefinite (Cholesky) or has a variance beyond ``max_variance``, a relative measurement
beyond the sender's detection range D_r.

Sequence numbers are compared with serial-number arithmetic (RFC 1982, 32 bits): ``seq`` is ahead of
the last accepted one ``last`` when ``d = (seq - last) mod 2^32`` is in ``[1, seq_window]``, a
duplicate when ``d = 0``, stale when it is at most ``seq_window`` behind (``d >= 2^32 - seq_window``,
also across the wrap) and a jump (corrupted, or a restarted sender) otherwise.
One corrupted number (a flipped high bit) is refused alone; ``resync_after`` refused numbers in a row
from one sender that increase by at most ``resync_gap`` each (lost messages leave gaps) are taken as the
sender's new sequence (a restart, or a corrupted number accepted before).  :class:`MessageLog` keeps every message sent and received with time and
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
    BAD_COVARIANCE = 7    # covariance not positive semidefinite, or a variance beyond max_variance
    OUT_OF_RANGE = 8      # relative measurement beyond the sender's D_r (or negative range)
    IMPLAUSIBLE = 9       # finite but beyond the physical bounds (pose, speed, bearing, reply time)
    FUTURE_STAMP = 10     # stamp later than now + max_future
    SEQ_JUMP = 11         # seq too far ahead of the last accepted (beyond seq_window)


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


_F32_MAX = float(np.finfo(np.float32).max)


def encode(m: CoopMessage) -> bytes:
    """Pack a message into :data:`WIRE_SIZE` bytes (the 6 unique covariance entries only).

    Raises ``ValueError`` when a field cannot be carried by the wire format: a pose, covariance,
    velocity or measurement beyond float32 (|v| > 3.4e38; NaN and inf are carried, the receiver
    refuses them), an id, kind or sequence number outside its integer field, or a wrong shape."""
    P = np.asarray(m.P, dtype=float)
    pose = np.asarray(m.pose, dtype=float).ravel()
    vel = np.asarray(m.v_global, dtype=float).ravel()
    if P.shape != (3, 3) or pose.shape != (3,) or vel.shape != (3,):
        raise ValueError(f"cannot encode: pose {pose.shape}, P {P.shape}, v_global {vel.shape}; "
                         "expected (3,), (3, 3), (3,)")
    has = 1 if m.has_relative else 0
    f32 = [float(m.reply_time), *pose, *(float(P[i, j]) for i, j in _TRIU), *vel]
    if has:
        f32 += [float(m.rho), float(m.phi)]
    big = [v for v in f32 if math.isfinite(v) and abs(v) > _F32_MAX]
    if big:
        raise ValueError(f"cannot encode: {big[0]!r} is beyond float32 (|v| <= {_F32_MAX:.4g})")
    try:
        return _STRUCT.pack(VERSION, int(m.kind), int(m.sender), int(m.receiver), int(m.seq) & 0xFFFFFFFF,
                            float(m.stamp), float(m.reply_time), *pose,
                            *(float(P[i, j]) for i, j in _TRIU), *vel,
                            has, float(m.rho) if has else 0.0, float(m.phi) if has else 0.0)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode: {e} (kind {m.kind}, sender {m.sender}, receiver {m.receiver})") from None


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


#: slack on the correlation matrix's diagonal for the Cholesky test: float32 rounding of a PSD
#: covariance perturbs its correlations by ~1e-7
_CORR_SLACK = 1e-6


def psd(P, max_variance: float = math.inf) -> bool:
    """Is symmetric ``P`` a covariance: variances in [0, max_variance] and positive semidefinite?

    Tested by Cholesky of the correlation matrix D^-1/2 P D^-1/2 (+ ``_CORR_SLACK`` I), which is
    scale-free: one huge variance cannot hide a negative eigenvalue of the other block (the old
    eigenvalue test had a tolerance relative to the trace).  A zero variance needs a zero row."""
    try:
        (a, b, c), (b2, d, e), (c2, e2, f) = (tuple(float(x) for x in row) for row in P)
    except (TypeError, ValueError):
        return False
    vals = (a, b, c, b2, d, e, c2, e2, f)
    if not all(math.isfinite(x) for x in vals):
        return False
    scale = 1.0 + max(abs(x) for x in vals)
    if abs(b - b2) > 1e-9 * scale or abs(c - c2) > 1e-9 * scale or abs(e - e2) > 1e-9 * scale:
        return False
    diag = (a, d, f)
    if min(diag) < 0.0 or max(diag) > max_variance:
        return False
    if min(diag) == 0.0:            # a zero variance: its row must be zero; test the rest
        M = np.array([[a, b, c], [b, d, e], [c, e, f]])
        nz = np.array(diag) > 0
        if np.any(M[~nz] != 0):
            return False
        if not nz.any():
            return True
        sd = np.sqrt(np.diag(M)[nz])
        C = M[np.ix_(nz, nz)] / np.outer(sd, sd)
        try:
            np.linalg.cholesky(C + _CORR_SLACK * np.eye(len(sd)))
        except np.linalg.LinAlgError:
            return False
        return True
    # Cholesky of the correlation matrix [[1, r01, r02], [r01, 1, r12], [r02, r12, 1]] + slack I
    sa, sd_, sf = math.sqrt(a), math.sqrt(d), math.sqrt(f)
    r01, r02, r12 = b / (sa * sd_), c / (sa * sf), e / (sd_ * sf)
    one = 1.0 + _CORR_SLACK
    l00 = math.sqrt(one)
    l10, l20 = r01 / l00, r02 / l00
    q11 = one - l10 * l10
    if not q11 > 0.0:
        return False
    l11 = math.sqrt(q11)
    l21 = (r12 - l20 * l10) / l11
    return one - l20 * l20 - l21 * l21 > 0.0


_psd = psd
_MOD = 1 << 32
_RESYNC_CANDIDATES = 4    # interleaved corrupted numbers do not break a run of the sender's real ones


class MessageValidator:
    """Receiver-side checks for one robot.  ``check`` returns ``(Reason, message or None)`` and counts.

    ``known``: ids of the group members; ``detection_range``: D_r per sender id (or a float for all);
    ``max_age``: the oldest acceptable stamp relative to ``now`` (inf = only ``stamp_window``);
    ``stamp_window``: no stamp older than this is ever accepted [s]; ``max_future``: the latest
    acceptable stamp after ``now`` (clock skew) [s]; ``max_position`` [m] bounds |x|, |y| and ρ;
    ``max_speed`` [m/s] bounds |ẋ|, |ẏ| (so ``time_align`` moves a pose at most
    max_speed * stamp_window); ``max_angle`` [rad] bounds |θ| and |φ|, ``max_turn_rate`` [rad/s]
    |θ̇|; ``max_variance`` the covariance diagonal; ``max_reply_time`` [s] the reply time (>= 0);
    ``seq_window``, ``resync_after`` and ``resync_gap``: sequence numbers (module docstring).
    """

    def __init__(self, own_id: int, known: Iterable[int], detection_range=math.inf, max_age=math.inf,
                 stamp_window: float = 60.0, max_future: float = 1.0, max_position: float = 1e4,
                 max_speed: float = 50.0, max_angle: float = 1e3, max_turn_rate: float = 100.0,
                 max_variance: float = 1e8, max_reply_time: float = 60.0, seq_window: int = 1 << 20,
                 resync_after: int = 3, resync_gap: int = 16):
        self.own_id = int(own_id)
        self.known = set(int(k) for k in known)
        self.detection_range = detection_range
        self.max_age = float(max_age)
        self.stamp_window = float(stamp_window)
        self.max_future = float(max_future)
        self.max_position = float(max_position)
        self.max_speed = float(max_speed)
        self.max_angle = float(max_angle)
        self.max_turn_rate = float(max_turn_rate)
        self.max_variance = float(max_variance)
        self.max_reply_time = float(max_reply_time)
        self.seq_window = int(seq_window)
        self.resync_after = int(resync_after)
        self.resync_gap = int(resync_gap)
        self.last_seq: Dict[int, int] = {}
        self._resync: Dict[int, tuple] = {}     # sender -> candidate runs (see _seq_reason); rebound, never mutated
        self.counts: Dict[Reason, int] = {r: 0 for r in Reason}

    def _dr(self, sender):
        if isinstance(self.detection_range, dict):
            return self.detection_range.get(sender, math.inf)
        return float(self.detection_range)

    def _implausible(self, m) -> bool:
        pose, vel = np.ravel(m.pose), np.ravel(m.v_global)
        return bool(abs(pose[0]) > self.max_position or abs(pose[1]) > self.max_position
                    or abs(pose[2]) > self.max_angle or abs(vel[0]) > self.max_speed
                    or abs(vel[1]) > self.max_speed or abs(vel[2]) > self.max_turn_rate
                    or not (0.0 <= m.reply_time <= self.max_reply_time)
                    or (m.has_relative and abs(m.phi) > self.max_angle))

    def _seq_reason(self, sender, seq):
        """OK / DUPLICATE / STALE / SEQ_JUMP by serial-number arithmetic, with the resync rule."""
        last = self.last_seq.get(sender)
        if last is None:
            return Reason.OK
        d = (seq - last) % _MOD
        if 1 <= d <= self.seq_window:
            return Reason.OK
        if d == 0:
            return Reason.DUPLICATE
        reason = Reason.STALE if d >= _MOD - self.seq_window else Reason.SEQ_JUMP
        # candidate new sequences of this sender: ((last refused seq, run length), ...), newest first; a
        # refused number extends the candidate it follows by at most resync_gap (a repeat keeps the run)
        cands = list(self._resync.get(sender, ()))
        for i, (c_seq, c_run) in enumerate(cands):
            step = (seq - c_seq) % _MOD
            if step <= self.resync_gap:
                del cands[i]
                run = c_run + (1 if step else 0)
                break
        else:
            run = 1
        self._resync = {**self._resync, sender: tuple([(seq, run)] + cands[:_RESYNC_CANDIDATES - 1])}
        return Reason.OK if run >= self.resync_after else reason

    def _reason(self, raw, now):
        if isinstance(raw, (bytes, bytearray, memoryview)):
            try:
                m = decode(bytes(raw))
            except (ValueError, struct.error):
                return Reason.BAD_FORMAT, None
        else:
            m = raw
            if (np.shape(m.pose) != (3,) or np.shape(m.P) != (3, 3) or np.shape(m.v_global) != (3,)
                    or not isinstance(m.seq, (int, np.integer))):
                return Reason.BAD_FORMAT, None
        floats = [m.stamp, m.reply_time, *np.ravel(m.pose), *np.ravel(m.P), *np.ravel(m.v_global)]
        if m.has_relative:
            floats += [m.rho, m.phi]
        if not all(math.isfinite(v) for v in floats):
            return Reason.NAN, m
        if self._implausible(m):
            return Reason.IMPLAUSIBLE, m
        if m.sender not in self.known or m.sender == self.own_id:
            return Reason.UNKNOWN_SENDER, m
        if m.receiver != self.own_id:
            return Reason.WRONG_RECEIVER, m
        r = self._seq_reason(m.sender, int(m.seq) % _MOD)
        if r != Reason.OK:
            return r, m
        if now - m.stamp > min(self.max_age, self.stamp_window):
            return Reason.STALE, m
        if m.stamp - now > self.max_future:
            return Reason.FUTURE_STAMP, m
        if not psd(m.P, self.max_variance):
            return Reason.BAD_COVARIANCE, m
        if m.has_relative and not (0.0 <= m.rho <= min(self._dr(m.sender), 2.0 * self.max_position)):
            return Reason.OUT_OF_RANGE, m
        return Reason.OK, m

    def check(self, raw, now: float):
        r, m = self._reason(raw, now)
        self.counts[r] += 1
        if r == Reason.OK:
            self.last_seq[m.sender] = int(m.seq) % _MOD
            if m.sender in self._resync:
                self._resync = {k: v for k, v in self._resync.items() if k != m.sender}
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

    def send_times(self) -> List[float]:
        """The time of every transmission, in order (``keep_entries`` only)."""
        return sorted(e.t for e in self.entries if e.direction == "tx")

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
