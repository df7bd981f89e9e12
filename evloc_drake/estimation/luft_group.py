"""The cooperative group (thesis ch. 11 scenarios) with the decentralized fusion of
:mod:`evloc_drake.estimation.fusion_luft`, run on recorded sensor data (beyond the thesis).  numpy only.

Input: the group plant's outputs at every step k (``systems.group.GroupPlant``: true state, measured
(v, w), range/bearing detections within D_r), recorded once per scenario and seed, so that this filter and
the thesis filters of ``systems.group.CooperativeEstimators`` see the same data.  Per step, as the
group's estimator does at its event t_k: advanced robots take their true pose with zero covariance
(thesis L13699); exchanges with this step's detections; prediction to t_{k+1} with the odometry of t_k
((3.11) mean, (5.42) covariance of ``models.group.odometry_predict``, ``F = A_p``).

Exchanges are delivered within the step (synchronous; the group diagram's network delivers them one step
later):

- ``"tcla"``: every robot that detects a neighbour exchanges with it (REQUEST with its measurement,
  REPLY), every step;
- ``"ecla"``: only a robot whose R_A (6.7) exceeds R_A,lim (Alg. 14's E2), with every neighbour it
  detects; with ``opportunistic_fraction`` f > 0 also, once per encounter, with a new neighbour while
  R_A > f R_A,lim (the group diagram's rule, ``coop.opportunistic_fraction``).

Each measurement is fused once (one-sided update, :meth:`fusion_luft.LuftRobot.receive`).  TCLA: by the
more uncertain robot of the pair (trace of P_xy; the observed robot then uses the measurement carried by
the request).  ECLA: the requester fuses its own measurement and the responder its own measurement of the
requester, if it has one this step.  The simulated sensors are white, so no error correlation is modelled.  Messages: the thesis
count (sent + received), 123 bytes each (79 + the factor fields), 147 with the third-party bound (default,
``third_party="bound"``: :meth:`fusion_luft.LuftRobot.bounded_prior`; ``"luft"``: Luft et al.'s approximation
alone, overconfident in coop10).  ECLA with the bound: a requester that gained nothing from a peer (the
bound left no information, :data:`fusion_luft.BOUND_NO_GAIN`) does not ask it again for ``no_gain_holdoff`` s.
Every pair update adds the second-order noise of the range/bearing model for the pair's prior (default
``second_order=True``, :func:`fusion_luft.range_bearing_second_order`): in coop10 the first-order audit
(``run(audit=True)``) expects NEES 1.8 where the first-order filter had 3.4 over 1200 s (seed 1), the gap
being the linearisation of close-range updates by robots with large covariances.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np

from evloc_drake.estimation import events
from evloc_drake.estimation import fusion_luft as fl
from evloc_drake.estimation import messages as mg
from evloc_drake.models import differential
from evloc_drake.models import group as gm

LUFT_WIRE_SIZE = mg.WIRE_SIZE + fl.EXTRA_BYTES
#: the ways to treat the cross terms with robots outside an exchanging pair (``LuftGroupConfig.third_party``)
THIRD_PARTY = ("bound", "luft")


@dataclass
class GroupRecord:
    """The plant's outputs at steps k = 0..K-1 (what the estimators read at their events)."""

    Ts: float
    X: np.ndarray            # (K, N, 5) true state
    odo: np.ndarray          # (K, N, 2) measured v, w
    rho: np.ndarray          # (K, N, N) NaN = not detected
    phi: np.ndarray          # (K, N, N)
    advanced: np.ndarray     # (N,) bool
    detection_range: np.ndarray
    comm_range: float
    noise: dict              # a_v, b_v, a_w, b_w, q_p, sigma_rho, sigma_phi, P0


@dataclass
class LuftGroupConfig:
    method: str = "tcla"     # "tcla" | "ecla"
    ra_lim: float = 3.73
    robot_area: float = 0.9136
    fuser: str = "uncertain"  # "uncertain" | "observer"
    gate: float = math.inf
    # ECLA, the group diagram's opportunistic exchange: while R_A > f R_A,lim, a neighbour that came into
    # D_r and has not been exchanged with in this encounter triggers one exchange (0 = off)
    opportunistic_fraction: float = 0.0
    iterations: int = 5       # iterated EKF in each pairwise update (1 = a single EKF step)
    # the cross terms with robots outside an exchanging pair: "bound" (LuftRobot.bounded_prior: tracked
    # dependent parts, the pair prior inflated to cover what Luft et al.'s approximation drops) | "luft"
    # (their approximation alone, overconfident when robots exchange in chains)
    third_party: str = "bound"
    # ECLA: [s] after an exchange in which the requester's bound left nothing to gain (a peer that knows no
    # more than it does), it does not ask that peer again for this long (the thesis CI variant's 2-s
    # hold-off between requests, coop5_linear.yaml)
    no_gain_holdoff: float = 2.0
    # the pair update's noise inflated by the second-order term of the range/bearing model
    # (fusion_luft.range_bearing_second_order; Bar-Shalom et al. 2001, 10.3.3): the curvature the
    # Jacobians ignore when the pair's relative position is uncertain on the scale of the range
    second_order: bool = True


@dataclass
class LuftGroupResult:
    est: np.ndarray          # (K, N, 3) after the correction at t_k
    P: np.ndarray            # (K, N, 3, 3)
    truth: np.ndarray        # (K, N, 3)
    advanced: np.ndarray
    log: mg.MessageLog
    counts: Dict[str, int] = field(default_factory=dict)
    #: run(audit=True): (K, N) expected position NEES trace(P_xy^-1 Sigma_xy), Sigma the estimator's actual
    #: error covariance to first order (its own Jacobians and gains, propagated over the whole team)
    expected: Optional[np.ndarray] = None

    def position_rmse(self):
        e = np.hypot(self.est[..., 0] - self.truth[..., 0], self.est[..., 1] - self.truth[..., 1])
        return np.sqrt(np.mean(e * e, axis=0))

    def nees(self):
        e = self.est[..., :2] - self.truth[..., :2]
        out = np.full(self.est.shape[1], np.nan)
        for i in range(len(out)):
            Pxy = self.P[:, i, :2, :2]
            ok = np.linalg.det(Pxy) > 1e-12
            if ok.any():
                out[i] = float(np.mean(np.einsum("ki,kij,kj->k", e[ok, i], np.linalg.inv(Pxy[ok]), e[ok, i])))
        return out

    def group(self):
        L = ~self.advanced
        out = dict(rmse=float(np.sqrt(np.mean(self.position_rmse()[L] ** 2))),
                   nees=float(np.nanmean(self.nees()[L])), messages=int(self.log.total_messages),
                   bytes=int(self.log.total_bytes))
        if self.expected is not None:
            out["expected_nees"] = float(np.mean(self.expected[:, L]))
        return out


def observer_rows(rho, phi, var_rho, var_phi):
    """Rows of our own measurement of the peer, as a function of (our state, the peer's pose)."""
    return lambda x_own, x_peer: fl.range_bearing_rows(x_own, x_peer, rho, phi, var_rho, var_phi)


def _second_order_noise(x_obs, x_tgt, Pii, Pjj, C):
    b, Re = fl.range_bearing_second_order(x_obs, x_tgt, fl.relative_position_cov(Pii, Pjj, C))
    return np.zeros_like(b), Re


def observer_second_order(x_own, x_peer, Pii, Pjj, C):
    """``receive``'s ``second_order`` for our own measurement of the peer: the extra noise of
    :func:`fusion_luft.range_bearing_second_order` (its bias is not applied: the iterated update already
    moves the linearisation point to the posterior)."""
    return _second_order_noise(x_own, x_peer, Pii, Pjj, C)


def observed_second_order(x_own, x_peer, Pii, Pjj, C):
    """The same for the peer's measurement of us."""
    return _second_order_noise(x_peer, x_own, Pii, Pjj, C)


def observed_rows(rho, phi, var_rho, var_phi):
    """Rows of the peer's measurement of us (carried by its request), as a function of (our state, the
    peer's pose)."""
    def rows(x_own, x_peer):
        nu, H_obs, H_tgt, R = fl.range_bearing_rows(x_peer, x_own, rho, phi, var_rho, var_phi)
        return nu, H_tgt, H_obs, R
    return rows


class _Audit:
    """The estimator's actual error covariance over the team, to first order: the error maps of every
    step applied with the filter's own Jacobians and gains (``e_i -= K_i (H_i e_i + H_j e_j + v)`` for a
    pairwise update, ``e_i = F e_i + w`` for a prediction; advanced robots' errors are zero)."""

    def __init__(self, N, P0, advanced):
        self.S = np.zeros((3 * N, 3 * N))
        for i in range(N):
            if not advanced[i]:
                self.S[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.diag(P0)
        self.adv = advanced

    def fused(self, i, j, gain):
        K, Hi, Hj, R = gain
        si, sj = slice(3 * i, 3 * i + 3), slice(3 * j, 3 * j + 3)
        T = np.eye(len(self.S))
        T[si, si] -= K @ Hi
        T[si, sj] -= K @ Hj
        S = T @ self.S @ T.T
        S[si, si] += K @ R @ K.T
        self.S = 0.5 * (S + S.T)

    def predict(self, i, F, Q):
        si = slice(3 * i, 3 * i + 3)
        self.S[si, :] = F @ self.S[si, :]
        self.S[:, si] = self.S[:, si] @ F.T
        self.S[si, si] += Q
        if self.adv[i]:
            self.S[si, :] = 0.0
            self.S[:, si] = 0.0

    def expected_nees(self, robots):
        out = np.full(len(robots), np.nan)
        for i, r in enumerate(robots):
            if not self.adv[i]:
                out[i] = float(np.trace(np.linalg.solve(r.P[:2, :2], self.S[3 * i:3 * i + 2, 3 * i:3 * i + 2])))
        return out


def run(rec: GroupRecord, cfg: LuftGroupConfig, audit: bool = False) -> LuftGroupResult:
    """The group filter on a record.  ``audit``: also the expected NEES of every robot at every step
    (:attr:`LuftGroupResult.expected`, 3N x 3N matrices per update: slow)."""
    if cfg.method not in ("tcla", "ecla") or cfg.fuser not in ("uncertain", "observer"):
        raise ValueError(f"unknown method {cfg.method!r} or fuser {cfg.fuser!r}")
    if cfg.third_party not in THIRD_PARTY:
        raise ValueError(f"unknown third_party {cfg.third_party!r} ({' | '.join(THIRD_PARTY)})")
    bound = cfg.third_party == "bound"
    so = bool(cfg.second_order)
    wire = LUFT_WIRE_SIZE + (fl.BOUND_EXTRA_BYTES if bound else 0)
    K, N = rec.X.shape[:2]
    nz = rec.noise
    vr, vp = nz["sigma_rho"] ** 2, nz["sigma_phi"] ** 2
    robots = [fl.LuftRobot(i, rec.X[0, i, :3].copy(), np.diag(nz["P0"]), bound_third_party=bound)
              for i in range(N)]
    adv = rec.advanced
    log = mg.MessageLog(range(N), keep_entries=False)
    est = np.zeros((K, N, 3))
    Ps = np.zeros((K, N, 3, 3))
    counts: Dict[str, int] = {}
    met = np.zeros((N, N), dtype=bool)
    aud = _Audit(N, nz["P0"], adv) if audit else None
    expected = np.zeros((K, N)) if audit else None
    hold_until = np.full((N, N), -np.inf)            # ECLA: no request to j before this step time

    def send(a, b, kind):
        log.tx(0.0, a.id, b.id, kind, wire)
        log.rx(0.0, b.id, a.id, kind, wire)
        pose, P = a.pose().copy(), a.pose_cov().copy()
        return a.outgoing(b.id), pose, P

    def note(st):
        counts[st] = counts.get(st, 0) + 1

    for k in range(K):
        X = rec.X[k]
        for i in np.nonzero(adv)[0]:
            robots[i].x = X[i, :3].copy()
            robots[i].P = np.zeros((3, 3))
            robots[i].dependent.clear()           # its error is zero: nothing of it is correlated
        rho, phi = rec.rho[k], rec.phi[k]
        valid = np.isfinite(rho) & np.isfinite(phi) & (rho > 0) & (rho <= rec.detection_range[:, None])
        met &= valid                                  # an encounter ends when the neighbour leaves D_r
        used = np.zeros((N, N), dtype=bool)           # (observer, target) measurements already fused
        for r in range(N):
            if adv[r] or not valid[r].any():
                continue
            a = robots[r]
            targets = np.nonzero(valid[r])[0]
            if cfg.method == "ecla":
                ra = events.area_ratio(a.P[:2, :2], cfg.robot_area)
                if ra <= cfg.ra_lim:
                    new = valid[r] & ~met[r]
                    if not (cfg.opportunistic_fraction > 0 and ra > cfg.opportunistic_fraction * cfg.ra_lim
                            and new.any()):
                        continue
                met[r, targets] = True
            for j in targets:
                if cfg.method == "ecla" and k * rec.Ts < hold_until[r, j]:
                    continue
                b = robots[j]
                m, pose_a, P_a = send(a, b, mg.REQUEST)
                own_ab = not used[r, j]
                used[r, j] = True
                # TCLA: the more uncertain robot uses r's measurement (the request carries it).  ECLA: the
                # requester, whose event asked for it, keeps its measurement and the responder uses its own
                # measurement of the requester, if it has one this step (no further message)
                b_takes = (own_ab and cfg.method == "tcla" and cfg.fuser == "uncertain" and not adv[j]
                           and np.trace(b.P[:2, :2]) > np.trace(P_a[:2, :2]))
                lin_b = so_b = None
                if b_takes:
                    lin_b = observed_rows(rho[r, j], phi[r, j], vr, vp)
                    so_b = observed_second_order if so else None
                elif cfg.method == "ecla" and not adv[j] and valid[j, r] and not used[j, r]:
                    used[j, r] = True
                    lin_b = observer_rows(rho[j, r], phi[j, r], vr, vp)
                    so_b = observer_second_order if so else None
                note(b.receive(m, pose_a, P_a, None if lin_b is None else lin_b(b.x, pose_a), gate=cfg.gate,
                               relinearize=lin_b, iterations=cfg.iterations, second_order=so_b)[0])
                if aud is not None and b.last_gain is not None:
                    aud.fused(j, r, b.last_gain)
                m, pose_b, P_b = send(b, a, mg.REPLY)
                lin_a = observer_rows(rho[r, j], phi[r, j], vr, vp) if own_ab and not b_takes else None
                so_a = observer_second_order if so and lin_a is not None else None
                st = a.receive(m, pose_b, P_b, None if lin_a is None else lin_a(a.x, pose_b), gate=cfg.gate,
                               relinearize=lin_a, iterations=cfg.iterations, second_order=so_a)[0]
                note(st)
                if aud is not None and a.last_gain is not None:
                    aud.fused(r, j, a.last_gain)
                if st == fl.BOUND_NO_GAIN and cfg.method == "ecla":
                    hold_until[r, j] = k * rec.Ts + cfg.no_gain_holdoff
        for i in range(N):
            est[k, i] = robots[i].x
            Ps[k, i] = robots[i].P
        if aud is not None:
            expected[k] = aud.expected_nees(robots)
        # prediction to t_{k+1}
        v, w = rec.odo[k, :, 0], rec.odo[k, :, 1]
        x0 = np.array([r.x for r in robots])
        xn, Q = gm.odometry_predict(x0, np.zeros((N, 3, 3)), v, w, rec.Ts, nz["a_v"], nz["b_v"], nz["a_w"],
                                    nz["b_w"], nz["q_p"])
        for i, r in enumerate(robots):
            F, _ = differential.pose_jacobians(x0[i], (float(v[i]), float(w[i])), rec.Ts)
            r.predict(F, Q[i], xn[i])
            if aud is not None:
                aud.predict(i, F, Q[i])
    for r in robots:
        for c, n in r.counts.items():
            counts[c] = counts.get(c, 0) + n
    return LuftGroupResult(est, Ps, rec.X[:, :, :3].copy(), adv.copy(), log, counts, expected)
