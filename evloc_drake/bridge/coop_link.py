"""The UDP links of several robots over the bridge (``evloc hil demo`` on a ``kind: coop`` diagram).

Two kinds of datagrams, both on 127.0.0.1 only, one port per receiver (no multicast):

* **cooperative messages** between the robots' bridges: each datagram is one 79-byte message of
  :mod:`evloc_drake.estimation.messages` (REQUEST, REPLY, PUSH, thesis §7.1.2), sent to the receiver's
  port found in the :class:`PeerTable`. :class:`CoopUdpLink` sends and receives them and counts every
  message (sent, received, bytes; a datagram of the wrong size or from an address outside the table is
  refused and counted by reason, never given to the agent).
* **arena frames** from the arena process (:mod:`evloc_drake.bridge.coop_world`) to each bridge: the
  robot's true state (for the advanced robot's global pose and for the error), its range/bearing
  detections of the others (7.1) and the PWM of the diagram's behaviour (:func:`arena_struct`);
* **truth datagrams** from each emulated brick to the arena: its sample k's exact true state in float64
  (:data:`TRUTH`). MAVLink's float32 LOCAL_POSITION_NED / ATTITUDE rounded a heading of 0 to -4.4e-8 rad,
  and a robot whose goal lies straight behind it (e = +-pi) then turned the other way from the
  simulation's robot (7-8 cm off until its next goal).

The diagram's ``network.latency`` is kept as in the simulation's Network: a message stamped t_s is given
to the agent at its first cycle with t >= t_s + latency (UDP on 127.0.0.1 is faster than a step; a
datagram that comes later is given when it comes). A fault ``loss`` drops that fraction of the outgoing
messages (seeded), for tests.
"""
from __future__ import annotations

import errno
import socket
import struct
from dataclasses import dataclass, field

import numpy as np

from evloc_drake.estimation import messages as mg
from evloc_drake.validation import ConfigError

HOST = "127.0.0.1"
ARENA_MAGIC = 0xA7E4
TRUTH_MAGIC = 0x7E57
TRUTH = struct.Struct("<HHId5d")
"""Truth datagram: magic, robot, sample k, t, x, y, theta, v, w (float64)."""


def pack_truth(robot: int, k: int, t: float, state) -> bytes:
    return TRUTH.pack(TRUTH_MAGIC, robot, k & 0xFFFFFFFF, t, *state)


def unpack_truth(raw: bytes):
    """(robot, k, t, state (5,)) of a truth datagram, or None if it is not one."""
    if len(raw) != TRUTH.size:
        return None
    v = TRUTH.unpack(raw)
    if v[0] != TRUTH_MAGIC:
        return None
    return int(v[1]), int(v[2]), float(v[3]), np.asarray(v[4:], dtype=float)


def arena_struct(n_robots: int) -> struct.Struct:
    """Arena frame: magic, robot, tick k, t, true state (x, y, theta, v, w), rho (N), phi (N), PWM (2)."""
    return struct.Struct(f"<HHId{5 + 2 * n_robots + 2}d")


def pack_arena(st: struct.Struct, robot: int, k: int, t: float, state, rho, phi, pwm) -> bytes:
    return st.pack(ARENA_MAGIC, robot, k & 0xFFFFFFFF, t, *state, *rho, *phi, *pwm)


@dataclass
class ArenaFrame:
    k: int
    t: float
    state: np.ndarray      # (5,) true x, y, theta, v, w
    rho: np.ndarray        # (N,) NaN = not detected
    phi: np.ndarray        # (N,)
    pwm: np.ndarray        # (2,) left, right [%]


def unpack_arena(st: struct.Struct, n_robots: int, robot: int, raw: bytes) -> ArenaFrame | None:
    """The frame, or None if it is not an arena frame for ``robot``."""
    if len(raw) != st.size:
        return None
    v = st.unpack(raw)
    if v[0] != ARENA_MAGIC or v[1] != robot:
        return None
    a = np.asarray(v[4:], dtype=float)
    N = n_robots
    return ArenaFrame(int(v[2]), float(v[3]), a[:5], a[5:5 + N], a[5 + N:5 + 2 * N], a[5 + 2 * N:])


class PeerTable:
    """Robot id -> (host, port) of its cooperative-message socket; parsed from ``0=PORT,1=PORT``."""

    def __init__(self, ports: dict):
        self.ports = {int(k): int(v) for k, v in ports.items()}
        self.by_port = {p: k for k, p in self.ports.items()}

    @classmethod
    def parse(cls, text: str) -> "PeerTable":
        ports = {}
        for item in filter(None, str(text).split(",")):
            k, sep, p = item.partition("=")
            if not sep or not k.strip().isdigit() or not p.strip().isdigit() or not 0 < int(p) < 65536:
                raise ConfigError(f"--peers {text!r}: expected ID=PORT,ID=PORT (ports in 1..65535)")
            ports[int(k)] = int(p)
        return cls(ports)

    def text(self) -> str:
        return ",".join(f"{k}={p}" for k, p in sorted(self.ports.items()))

    def address(self, robot: int):
        return (HOST, self.ports[int(robot)])


def bind_udp(port: int, what: str) -> socket.socket:
    """A non-blocking UDP socket on 127.0.0.1:``port``; a port in use is a one-line ConfigError."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((HOST, int(port)))
    except OSError as e:
        s.close()
        why = "already in use" if e.errno == errno.EADDRINUSE else (e.strerror or str(e))
        raise ConfigError(f"{what} udp {HOST}:{port}: {why}; stop the other process or choose another port") from None
    s.setblocking(False)
    return s


def drain(sock: socket.socket, max_n: int = 10000):
    """Every datagram waiting on ``sock``: [(data, (host, port))]."""
    out = []
    for _ in range(max_n):
        try:
            out.append(sock.recvfrom(4096))
        except (BlockingIOError, InterruptedError):
            break
        except OSError:        # e.g. ECONNREFUSED reported for an earlier send to a closed peer
            continue
    return out


@dataclass
class LinkCounts:
    sent: int = 0
    received: int = 0
    bytes_sent: int = 0
    bytes_received: int = 0
    dropped_fault: int = 0                  # dropped on purpose (fault ``loss``)
    send_errors: int = 0                    # the OS refused the datagram (peer gone)
    refused: dict = field(default_factory=lambda: {"size": 0, "unknown_peer": 0})
    sent_by_kind: dict = field(default_factory=lambda: {"request": 0, "reply": 0, "push": 0})

    def as_dict(self) -> dict:
        return dict(sent=self.sent, received=self.received, messages=self.sent + self.received,
                    bytes_sent=self.bytes_sent, bytes_received=self.bytes_received,
                    dropped_fault=self.dropped_fault, send_errors=self.send_errors,
                    refused=dict(self.refused), sent_by_kind=dict(self.sent_by_kind))


_STAMP = struct.Struct("<d")
_STAMP_AT = struct.calcsize("<BBHHI")        # the stamp follows version, kind, sender, receiver, seq
_KIND_NAME = {mg.REQUEST: "request", mg.REPLY: "reply", mg.PUSH: "push"}


class CoopUdpLink:
    """One robot's cooperative-message socket: :meth:`send` to a peer, :meth:`receive` the inbox.

    A message is counted as sent when it is handed to the network (also when the fault ``loss`` drops
    it, as the simulation's Network counts a lost message as sent) and as received when it reaches
    the agent, the thesis's count (principle 12)."""

    def __init__(self, robot: int, port: int, peers: PeerTable, loss: float = 0.0, seed: int = 0,
                 latency: float = 0.0):
        self.robot = int(robot)
        self.latency = float(latency)
        self.held: list = []               # (due time, sender, raw): arrived, not yet due
        self.peers = peers
        self.sock = bind_udp(port, f"robot {robot}'s cooperative link")
        self.loss = float(loss)
        self._rng = np.random.default_rng(seed)
        self.counts = LinkCounts()
        self.entries: list = []            # (t, robot, rx 1 / tx 0, peer, kind, nbytes), as the simulation's log

    def send(self, receiver: int, kind: int, raw: bytes, t: float = float("nan")) -> None:
        c = self.counts
        self.entries.append((t, self.robot, 0, int(receiver), int(kind), len(raw)))
        c.sent += 1
        c.bytes_sent += len(raw)
        c.sent_by_kind[_KIND_NAME.get(kind, "request")] += 1
        if self.loss > 0 and self._rng.random() < self.loss:
            c.dropped_fault += 1
            return
        try:
            self.sock.sendto(raw, self.peers.address(receiver))
        except OSError:
            c.send_errors += 1

    def receive(self, t: float = float("nan")) -> list:
        """[(sender, receiver, raw)] of the messages due at ``t`` (the receiver's time), as the group
        estimator's inbox; the others arrived early and are held."""
        c = self.counts
        for raw, (_, port) in drain(self.sock):
            sender = self.peers.by_port.get(port)
            if len(raw) != mg.WIRE_SIZE:
                c.refused["size"] += 1
            elif sender is None:
                c.refused["unknown_peer"] += 1
            else:
                stamp = _STAMP.unpack_from(raw, _STAMP_AT)[0]
                due = stamp + self.latency if np.isfinite(stamp) else -np.inf   # a NaN stamp: the validator's
                self.held.append((due, sender, raw))
        now = t if np.isfinite(t) else np.inf
        ready = sorted((h for h in self.held if h[0] <= now + 1e-9), key=lambda h: h[0])
        self.held = [h for h in self.held if h[0] > now + 1e-9]
        out = []
        for _, sender, raw in ready:
            out.append((sender, self.robot, raw))
            c.received += 1
            c.bytes_received += len(raw)
            self.entries.append((t, self.robot, 1, int(sender), int(raw[1]), len(raw)))   # byte 1: the kind
        return out

    def close(self) -> None:
        self.sock.close()
