"""The Luft fusion's exchanges over a network with one-step delivery (the group diagram).  numpy only.

:mod:`~evloc_drake.estimation.fusion_luft` (Luft, Schubert, Roumeliotis and Burgard, IJRR 2018) hands a
robot's cross-covariance factor to the peer in every message (:meth:`LuftRobot.outgoing` replaces it by
the identity); the receiver multiplies it into its own factor.  That is exact only if the two halves never
cross: if both robots of a pair send at the same step, each receives a factor that pairs with one the
other has already given away, and :meth:`LuftRobot.receive` must refuse it (``factor_mismatch``: both
covariances doubled, the pair restarts from zero cross-covariance).

In the group diagram a message sent at t_k is delivered at t_{k+1} (latency <= Ts).  :func:`holds_turn`
gives every pair a turn that alternates with the steps: the lower id may send at even steps, the higher
at odd ones.  A message sent on one's turn arrives on the peer's turn, so a request and its reply always
alternate and no two factors of a pair are ever in flight at once; a lost or late message (loss, latency
> Ts) shows up as a version mismatch and is refused and counted by the receiver, as fusion_luft
specifies.

The schedule (:class:`~evloc_drake.systems.group.CooperativeEstimators`).  Every factor message is fused
by its receiver, once per sender and step: its own detection of the sender, plus the sender's measurement
of it when the sender is an advanced robot (which fuses nothing itself); otherwise the books only.  A
request is always answered (on the next step, the responder's turn).  TCLA: on its turn a robot sends
every neighbour in D_r a REQUEST, or the REPLY when it has one to send, so a pair in range exchanges one
message per step and each robot fuses its detection of the other every second step (the numpy loop of
:mod:`~evloc_drake.estimation.luft_group`, synchronous, makes two exchanges per pair and step, four
messages).  ECLA: Alg. 14's event (R_A > R_A,lim, or the opportunistic exchange) sends requests to the
neighbours whose turn it is; the responder fuses its detection of the requester, the requester its own
detection of the responder when the reply comes; a reply that leaves the requester no better than when it
asked (:func:`no_gain`) holds requests to that peer off for :data:`NO_GAIN_HOLDOFF` s.

Message layout: the 79-byte pose message of :mod:`~evloc_drake.estimation.messages`, then the factor
fields (:data:`fusion_luft.EXTRA_BYTES` = 44: 123 bytes), then, with the third-party bound, the sender's
dependent pose covariance (:data:`fusion_luft.BOUND_EXTRA_BYTES` = 24: 147 bytes) (:func:`wire_size`).

Measurement rows (:func:`own_rows`, :func:`carried_rows`): the receiver's own range/bearing (7.1) of the
sender at the receive time, and, from an advanced sender (which fuses nothing itself), the sender's
measurement of the receiver carried by the message; with ``coop.luft_second_order: true`` (off by default
here, on in the numpy group loop) each with the range/bearing model's second-order noise
(:func:`fusion_luft.range_bearing_second_order`).  The sender's pose is the message's, shifted to the
receive time with its global velocity (:func:`~evloc_drake.estimation.cooperative.time_align`); the
cross-covariance formed from the factors is the one with the sender's error at the message stamp.
"""
from __future__ import annotations

import copy
import math

import numpy as np

from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import luft_group as lg
from evloc_drake.estimation import messages as mg

#: relinearisations of each pairwise update (iterated EKF), as the numpy group loop
ITERATIONS = lg.LuftGroupConfig.iterations
#: the ways to treat the cross terms with robots outside a pair, as the numpy group loop
THIRD_PARTY = lg.THIRD_PARTY


def wire_size(bound: bool) -> int:
    """Bytes of one message: 79 + 44 (factor fields) [+ 24 with the third-party bound]."""
    return mg.WIRE_SIZE + fl.EXTRA_BYTES + (fl.BOUND_EXTRA_BYTES if bound else 0)


def holds_turn(k: int, me: int, peer: int) -> bool:
    """May robot ``me`` send a factor to ``peer`` at step ``k``?  The lower id at even steps, the higher at
    odd ones."""
    return (int(k) % 2 == 0) == (int(me) < int(peer))


def pack(base: bytes, factor: fl.FactorMessage, bound: bool) -> bytes:
    """The pose message followed by the factor fields."""
    return base + factor.pack(bound=bound)


def split(raw: bytes, bound: bool):
    """``(pose message bytes, factor field bytes)``; ``ValueError`` when the length is not
    :func:`wire_size` (a thesis-format message, or a truncated one)."""
    n = wire_size(bound)
    if len(raw) != n:
        raise ValueError(f"Luft message of {len(raw)} bytes, expected {n}")
    return raw[:mg.WIRE_SIZE], raw[mg.WIRE_SIZE:]


def copy_robot(r: fl.LuftRobot) -> fl.LuftRobot:
    """An independent copy of a :class:`LuftRobot` (a Drake abstract state is cloned every step).  The
    arrays of the factors and dependent parts are replaced, never written in place, by LuftRobot, so
    they are shared; the containers, the state and the counters are copied."""
    c = copy.copy(r)
    c.x = r.x.copy()
    c.P = r.P.copy()
    c.factors = {j: fl.Factor(f.sigma, f.version, f.paired_version, f.peer_epoch) for j, f in r.factors.items()}
    c.counts = dict(r.counts)
    c._dropped = set(r._dropped)
    c.dependent = dict(r.dependent)
    return c


def own_rows(rho, phi, var_rho, var_phi):
    """Our own range/bearing of the peer: ``(rows, second-order noise)``, as the numpy group loop's."""
    return lg.observer_rows(rho, phi, var_rho, var_phi), lg.observer_second_order


def carried_rows(rho, phi, var_rho, var_phi):
    """The peer's range/bearing of us, carried by its message: ``(rows, second-order noise)``."""
    return lg.observed_rows(rho, phi, var_rho, var_phi), lg.observed_second_order


def fuse(robot: fl.LuftRobot, factor: fl.FactorMessage, peer_pose, peer_P, groups, gate=math.inf,
         iterations=ITERATIONS, second_order=False):
    """One received message at ``robot``: :meth:`LuftRobot.receive` with the observation ``groups``
    (pairs of :func:`own_rows` / :func:`carried_rows`: row functions of (own state, peer pose), evaluated at
    the prior and relinearised, and their second-order noise, used when ``second_order``, as
    ``LuftGroupConfig.second_order``), or the books only when there are none.  Returns ``(status, nis)``."""
    if not groups:
        return robot.receive(factor, peer_pose, peer_P, None)
    row_fns = [g[0] for g in groups]
    rows = [f(robot.x, peer_pose) for f in row_fns]
    return robot.receive(factor, peer_pose, peer_P, rows, gate=gate, relinearize=row_fns, iterations=iterations,
                         second_order=[g[1] for g in groups] if second_order else None)


def predict_all(robots, x_new, F, Q):
    """Every robot's prediction: ``x = x_new``, ``P = F P F^T + Q``, factors and dependent parts by F."""
    for i, r in enumerate(robots):
        r.predict(F[i], Q[i], x_new[i].copy())


#: [s] ECLA: after an exchange in which the requester's bound left nothing to gain, it does not ask that
#: peer again for this long (``luft_group.LuftGroupConfig.no_gain_holdoff``)
NO_GAIN_HOLDOFF = 2.0


def no_gain(status, P_after, trace_asked) -> bool:
    """ECLA's hold-off test on a fused reply: the third-party bound left nothing to gain
    (``BOUND_NO_GAIN``), or the exchange left the requester's pose covariance no smaller (trace) than when
    it asked.  The second is the test of the numpy loop (:mod:`luft_group`, exchanges within a step) with
    the round trip's delay: two steps of prediction are added meanwhile, and a peer that knows no more than
    we did only gives those back."""
    return status == fl.BOUND_NO_GAIN or (status == fl.OK and float(np.trace(P_after)) >= trace_asked)
