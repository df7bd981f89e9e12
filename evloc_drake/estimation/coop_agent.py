"""The cooperative agent of one robot: the protocol of thesis §7.1.2 (principles 5-8) and Alg. 13/14.

numpy only, one robot, no knowledge of how many robots there are or how messages travel: the group
simulation (:mod:`evloc_drake.systems.group`, all robots in one Drake system), the MRCLAM replay
(:mod:`evloc_drake.estimation.mrclam_replay`, in-process or over a network) and a robot over the bridge
each hold one :class:`CoopAgent` per robot and call the same phases:

- **event check** (principle 7): :meth:`CoopAgent.event` (the events of §1.3.5 through a
  :class:`~evloc_drake.estimation.cooperative.CooperativeTrigger`: E2 R_A > R_A,lim (6.7), E4, E5, E7;
  a request needs a neighbour in D_r), and :meth:`CoopAgent.deferred_event` (the batched ECLA, which keeps
  observing for a while after the event before it requests);
- **messages out**: :meth:`CoopAgent.message` numbers and encodes a REQUEST, REPLY or PUSH in the wire
  format of :mod:`evloc_drake.estimation.messages`; :meth:`CoopAgent.open_exchange` records which
  neighbours a request awaits, until ``reply_timeout``; :meth:`CoopAgent.retry_due` names the awaited
  neighbours a request is sent to again (a lost request or reply, :class:`RetryPolicy`: bounded retries
  with backoff, within the exchange's ``reply_timeout``);
- **messages in**: :meth:`CoopAgent.accept` runs the receiver's validator (refused messages are counted
  there by reason); :meth:`CoopAgent.reply_awaited` matches a REPLY to the open exchange;
  :meth:`CoopAgent.close_exchange` ends an exchange that is complete or timed out;
  :meth:`CoopAgent.note_reply` keeps the help list (principle 8) and :meth:`CoopAgent.push_due` paces the
  altruistic pushes;
- **fusion**: :meth:`CoopAgent.fuse` is the relative correction ``z = H3 x_pose + noise(R)`` through a
  swappable kernel of :data:`~evloc_drake.estimation.cooperative.FUSION_KERNELS` (``fusion: kf | ci``),
  and :meth:`CoopAgent.fused` records a completed cooperative correction (resets E4/E7).
- ``fusion="luft"``: the decentralized filter of :mod:`~evloc_drake.estimation.fusion_luft` (the robot's
  ``LuftRobot``: state, covariance, cross-covariance factors; held by the caller with the filter state).
  :meth:`CoopAgent.message` appends the factor the robot hands to the receiver
  (:mod:`~evloc_drake.estimation.luft_exchange`: 123 bytes, 147 with the third-party bound) and
  :meth:`CoopAgent.accept_luft` splits an arriving message into the validated pose message and its
  factor fields; the pairwise update is :func:`~evloc_drake.estimation.luft_exchange.fuse`.

The robot's filter state ``(x, P)`` is not part of the agent: it belongs to the robot's local filter and
is passed in (the group simulation keeps all robots' states stacked for its vectorised prediction).
Which measurement rows are fused (this step's detections, (7.1) rows or z_r of (7.2)-(7.4), or the
batched observations of :mod:`evloc_drake.estimation.batch_correction`) is the caller's measurement model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Optional

from evloc_drake.estimation import cooperative as co
from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import luft_exchange as lx
from evloc_drake.estimation import messages as mg

__all__ = ["CoopAgent", "Exchange", "RetryPolicy"]

#: tolerance on times compared with a period (grid times are sums of floats)
TIME_TOL = 1e-9


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of a request within its exchange: a neighbour whose reply has not come ``after`` s after
    the request is sent the request again, then again ``after * backoff`` s after that, and so on, at
    most ``retries`` times and only before the exchange's deadline (``reply_timeout``).  ``retries=0``:
    no retry (thesis)."""

    retries: int = 0
    after: float = 0.3           # [s] wait for the reply before the first retry
    backoff: float = 1.5         # each further wait is this many times the previous one

    def __post_init__(self):
        if not (isinstance(self.retries, int) and self.retries >= 0):
            raise ValueError(f"RetryPolicy.retries = {self.retries!r} is not allowed: an integer >= 0")
        if not (self.after > 0 and self.backoff >= 1.0):
            raise ValueError(f"RetryPolicy after = {self.after!r}, backoff = {self.backoff!r} are not allowed: "
                             "after > 0 s, backoff >= 1")

    def wait(self, tries: int) -> float:
        """The wait after the ``tries``-th request (1 = the first) before the next one, or inf when no
        retry is left."""
        return self.after * self.backoff ** (tries - 1) if tries <= self.retries else math.inf


@dataclass(frozen=True)
class Exchange:
    """An open request: replies are awaited from ``awaited`` until ``deadline`` [s]; ``tries`` requests
    went to each awaited neighbour so far (1 + retries), the next retry is due at ``next_retry``."""

    deadline: float
    awaited: frozenset
    tries: int = 1
    next_retry: float = math.inf


class CoopAgent:
    """One robot's side of the cooperative protocol (see the module docstring for the phases).

    ``known``: the robot ids the validator accepts as senders; ``detection_range``: D_r, a number or
    ``{sender: D_r}`` (a message whose range exceeds the sender's D_r is refused); ``max_age``: older
    message stamps are refused as stale; ``trigger``: the event configuration
    (:class:`~evloc_drake.estimation.cooperative.TriggerConfig`); ``fusion``: a key of
    :data:`~evloc_drake.estimation.cooperative.FUSION_KERNELS` or a kernel function, or ``"luft"``
    (``luft_bound``: the messages carry the third-party bound's dependent covariance, 147 bytes, else 123).
    """

    def __init__(self, robot_id: int, known: Iterable[int], trigger: co.TriggerConfig, fusion="kf",
                 detection_range=math.inf, max_age=math.inf, retry: RetryPolicy = RetryPolicy(),
                 luft_bound: bool = False):
        self.id = int(robot_id)
        self.luft_bound = bool(luft_bound)
        if fusion == "luft":
            self.fusion = None                 # the pairwise update is luft_exchange.fuse on the LuftRobot
        else:
            self.fusion = co.fusion_kernel(fusion)
        self.validator = mg.MessageValidator(self.id, known, detection_range=detection_range, max_age=max_age)
        self.trigger = co.CooperativeTrigger(trigger)
        self.seq = 0
        self.exchange: Optional[Exchange] = None
        self.last_request = -math.inf          # time of the last exchange this robot initiated
        self.pending: Optional[float] = None   # deferred event: time at which the request is due
        self.help: frozenset = frozenset()     # neighbours we see that do not see us (principle 8)
        self.last_push: dict = {}              # neighbour -> time of our last altruistic push to it
        self.retry = retry
        self.retries_sent = 0                  # requests sent again (each also counted as a message)
        self.budget = None                     # a shared estimation.budget.GroupBudget (E2 on its limit)

    def copy(self) -> "CoopAgent":
        """An independent copy (a Drake abstract state is cloned every step)."""
        c = CoopAgent.__new__(CoopAgent)
        c.__dict__.update(self.__dict__)
        c.validator = self.validator.copy() if hasattr(self.validator, "copy") else _copy_validator(self.validator)
        c.trigger = self.trigger.copy()
        c.last_push = dict(self.last_push)
        return c

    # -- event check ---------------------------------------------------------------------------------

    def ra(self, P) -> float:
        """R_A of the pose covariance (6.7)."""
        return self.trigger.ra(P)

    def event(self, P, neighbours, pose=None, t=None) -> int:
        """The events that fire now (bit mask of ``co.EV_*``; 0 = no request).  ``neighbours``: ids in D_r."""
        if self.budget is not None:
            return self.budget.event(self.trigger, P, neighbours, pose, t)
        return self.trigger.check(P, neighbours, pose)[0]

    def deferred_event(self, P, neighbours, pose, t, defer) -> bool:
        """The event arms a request ``defer`` s later (the batched ECLA keeps observing meanwhile); True
        once, when the armed request is due."""
        if self.pending is None and self.event(P, neighbours, pose, t):
            self.pending = t + defer
        if self.pending is None or t < self.pending - TIME_TOL:
            return False
        self.pending = None
        return True

    # -- messages out --------------------------------------------------------------------------------

    def message(self, kind, receiver, stamp, pose, P, v_global, rho=math.nan, phi=math.nan,
                factor: Optional[fl.FactorMessage] = None) -> bytes:
        """The next message of this robot (sequence number incremented), encoded for the wire.  ``factor``
        (``fusion="luft"``: ``LuftRobot.outgoing(receiver)``, handed over) is appended (:mod:`luft_exchange`)."""
        self.seq += 1
        if self.budget is not None:
            self.budget.spend(stamp)
        raw = mg.encode(mg.CoopMessage(kind, self.id, int(receiver), self.seq, stamp, pose, P, v_global,
                                       rho, phi, 0.0))
        if factor is not None:
            raw = lx.pack(raw, factor, self.luft_bound)
        return raw

    def open_exchange(self, targets, t, timeout):
        """A request went to ``targets`` at ``t``: await their replies for ``timeout`` s."""
        self.exchange = Exchange(t + timeout, frozenset(int(j) for j in targets), 1, t + self.retry.wait(1))
        self.last_request = t

    def retry_due(self, t, wanted=None) -> frozenset:
        """The awaited neighbours the request goes to again now (empty if no retry is due, none is left,
        or the exchange is past its deadline); the retry is then marked sent.  ``wanted``: only these
        neighbours are worth a retry (the caller's rule, e.g. a reply we would still fuse); the others stay
        awaited (a late reply is still taken) but are not sent the request again."""
        ex = self.exchange
        if ex is None or not ex.awaited or t < ex.next_retry - TIME_TOL or t >= ex.deadline - TIME_TOL:
            return frozenset()
        targets = ex.awaited if wanted is None else ex.awaited & frozenset(wanted)
        tries = ex.tries + 1
        self.exchange = replace(ex, tries=tries, next_retry=t + self.retry.wait(tries))
        self.retries_sent += len(targets)
        return targets

    @property
    def waiting(self) -> bool:
        return self.exchange is not None

    # -- messages in ---------------------------------------------------------------------------------

    def accept(self, raw: bytes, t):
        """The receiver's validator (counted by reason): ``(reason, CoopMessage or None)``."""
        return self.validator.check(raw, t)

    def accept_luft(self, raw: bytes, t):
        """``fusion="luft"``: the validator on the pose message, then the factor fields:
        ``(reason, CoopMessage or None, FactorMessage or None)``.  A message of the wrong length (e.g. the
        79-byte thesis format: no factor) is refused as ``BAD_FORMAT`` and counted."""
        try:
            base, tail = lx.split(raw, self.luft_bound)
        except ValueError:
            self.validator.counts[mg.Reason.BAD_FORMAT] += 1
            return mg.Reason.BAD_FORMAT, None, None
        reason, m = self.validator.check(base, t)
        if m is None:
            return reason, None, None
        return reason, m, fl.FactorMessage.unpack(tail, m.sender, self.id)

    def reply_awaited(self, sender) -> bool:
        """True if the open exchange awaited a reply from ``sender`` (it then no longer does)."""
        ex = self.exchange
        if ex is None or sender not in ex.awaited:
            return False
        self.exchange = replace(ex, awaited=ex.awaited - {sender})
        return True

    def exchange_over(self, t) -> bool:
        """The open exchange is complete (every reply in) or timed out."""
        ex = self.exchange
        return ex is not None and (not ex.awaited or t >= ex.deadline - TIME_TOL)

    def close_exchange(self, t) -> Optional[int]:
        """End the exchange if :meth:`exchange_over`; returns the number of replies that never came
        (None if nothing was closed)."""
        if not self.exchange_over(t):
            return None
        missing = len(self.exchange.awaited)
        self.exchange = None
        return missing

    def note_reply(self, sender, sees_us: bool):
        """Principle 8: a neighbour whose message carried no measurement of us goes on the help list."""
        self.help = (self.help - {sender}) if sees_us else (self.help | {sender})

    def push_due(self, peer, t, interval, tol=TIME_TOL) -> bool:
        """An altruistic push to ``peer`` is due (at most one per ``interval`` s); True marks it sent."""
        if t - self.last_push.get(peer, -math.inf) < interval - tol:
            return False
        if self.budget is not None and not self.budget.push_allowed(t):
            return False
        self.last_push[peer] = t
        return True

    # -- fusion --------------------------------------------------------------------------------------

    def fuse(self, x, P, z, H3, R, idx=co.POSE, wrap_theta=True):
        """One relative correction through this agent's fusion kernel: ``(x, P, status, info)``."""
        if self.fusion is None:
            raise ValueError("fusion 'luft' has no pose-correction kernel: use luft_exchange.fuse on the LuftRobot")
        return self.fusion(x, P, z, H3, R, idx, wrap_theta=wrap_theta)

    def fused(self, senders):
        """A cooperative correction with ``senders`` was made (E4 and E7 restart for them)."""
        self.trigger.contacted(senders)


def _copy_validator(v: mg.MessageValidator) -> mg.MessageValidator:
    """A copy of a validator's mutable record (its per-sender sequence numbers and counters)."""
    c = mg.MessageValidator.__new__(mg.MessageValidator)
    c.__dict__.update(v.__dict__)
    c.last_seq = dict(v.last_seq)
    c.counts = dict(v.counts)
    return c
