"""Batched cooperative correction (the MRCLAM replay's ECLA/TCLA rows): a robot's buffered
range/bearing observations of a neighbour, referred to now with its own odometry, fused in one update.

numpy only.  :func:`back_propagate` (the pose at an earlier time from the current estimate and the own
odometry since then), :func:`batch_rows` (the (7.1) rows of every buffered observation with the
neighbour's pose covariance folded into R, shifted with its global velocity, §2.6.5) and
:func:`batch_update` (per-observation innovation gating, then one pose-block correction through a fusion
kernel of :data:`~evloc_drake.estimation.cooperative.FUSION_KERNELS`).
"""
from __future__ import annotations

import math

import numpy as np

from evloc_drake.estimation import cooperative as co
from evloc_drake.models import relative as rel
from evloc_drake.models.relative import relative_motion


def back_propagate(x, odo_then, odo_now):
    """The pose at an earlier time, from the current estimate ``x`` and the robot's own odometry
    since then: x(then) = x (-) (motion from then to now).  Returns (pose, d/dtheta of its position)."""
    d = relative_motion(odo_then, odo_now)
    th = x[2] - d[2]
    c, s = math.cos(th), math.sin(th)
    p = np.array([x[0] - (c * d[0] - s * d[1]), x[1] - (s * d[0] + c * d[1]), th])
    dp_dth = -np.array([-s * d[0] - c * d[1], c * d[0] - s * d[1]])
    return p, dp_dth


def batch_rows(x, info: co.NeighbourInfo, obs, t, odo_now, var_rho, var_phi, align_acc=0.0, odo_at=None):
    """Rows of a batched cooperative correction with neighbour ``info`` (received at ``t``).

    ``obs`` are the robot's own buffered range/bearing observations of that neighbour,
    ``(t_j, rho_j, phi_j, odo_pose_j)``.  Each is referred to the current pose through the robot's own
    odometry since t_j (own pose at t_j = x (-) motion), and to the neighbour's pose at t_j by
    shifting the received pose (which refers to ``info.stamp``) with its global velocity (§2.6.5);
    ``align_acc`` inflates R for that shift (sigma = align_acc dt^2 / 2 per axis).  The neighbour's
    measurement of us carried by the message (if any) was taken at ``info.stamp``; ``odo_at(stamp)``
    gives our odometry pose then.  The neighbour's pose error is common to all rows, so R has the full
    ``G P_R G^T`` block (no double counting inside a batch).
    Returns ``(z, h, H (m x 3), R, bearing_rows, groups)`` or None; ``groups`` lists each
    observation's row indices (for per-observation gating)."""
    q_ref = np.asarray(info.pose, dtype=float)
    vg = np.asarray(info.v_global, dtype=float)
    zs, hs, Hs, Gs, sv, groups = [], [], [], [], [], []
    for (tj, rho, phi, oj) in obs:
        pj, dpj_dth = back_propagate(x, oj, odo_now)
        lag = tj - info.stamp
        qj = q_ref[:2] + vg[:2] * lag
        dx, dy = qj[0] - pj[0], qj[1] - pj[1]
        r2 = dx * dx + dy * dy
        if r2 < 1e-6:
            continue
        r = math.sqrt(r2)
        h = [r, float(rel.wrap(math.atan2(dy, dx) - pj[2]))]
        Jp = np.array([[-dx / r, -dy / r], [dy / r2, -dx / r2]])       # d h / d p_j
        H = np.zeros((2, 3))
        H[:, :2] = Jp
        H[:, 2] = Jp @ dpj_dth + np.array([0.0, -1.0])
        G = np.zeros((2, 3))
        G[:, :2] = -Jp
        n = len(zs)
        groups.append([n, n + 1])
        zs += [rho, phi]; hs += h; Hs.append(H); Gs.append(G)
        sa = 0.5 * align_acc * lag * lag
        sv.append(np.diag([var_rho, var_phi]) + (G[:, :2] @ G[:, :2].T) * sa * sa)
    if info.sees_us:
        if odo_at is not None:
            p1, dp_dth = back_propagate(x, odo_at(info.stamp), odo_now)
        else:
            p1, dp_dth = np.asarray(x[:3], dtype=float), np.zeros(2)
        h, H1, H2 = rel.neighbour_rb_model(p1, q_ref)
        H1 = H1.copy()
        H1[:, 2] = H1[:, :2] @ dp_dth + H1[:, 2]
        n = len(zs)
        groups.append([n, n + 1])
        zs += [info.rho_nb, info.phi_nb]; hs += list(h); Hs.append(H1); Gs.append(H2)
        sv.append(np.diag([var_rho, var_phi]))
    if not zs:
        return None
    H = np.vstack(Hs)
    G = np.vstack(Gs)
    m = len(zs)
    R = G @ np.asarray(info.P, dtype=float) @ G.T
    for g, B in zip(groups, sv):
        R[np.ix_(g, g)] += B
    return np.array(zs), np.array(hs), H, 0.5 * (R + R.T), list(range(1, m, 2)), groups


def batch_update(x, P, pairs, t, odo_now, var_rho, var_phi, fusion="kf", gate=math.inf, align_acc=0.0,
                 odo_at=None):
    """Cooperative correction of the pose with the rows of :func:`batch_rows` for one or more
    ``(info, obs)`` pairs, stacked in one update (cascade-reduced: pose block only).  ECLA calls it
    once per neighbour (sequential, principle 11); TCLA once with every neighbour (Alg. 13).

    Observations whose own normalised innovation exceeds ``gate`` per row are dropped (camera
    outliers), the rest are fused together (Kalman, or covariance intersection with ``fusion="ci"``).
    Different neighbours' rows are independent (block-diagonal R).  Returns
    ``(x, P, n_rows_fused, n_obs_refused)``."""
    Hs, Rs, nus = [], [], []
    Pp = P[:3, :3]
    bad = 0
    for info, obs in pairs:
        rows = batch_rows(x, info, obs, t, odo_now, var_rho, var_phi, align_acc, odo_at)
        if rows is None:
            continue
        z, h, H, R, brows, groups = rows
        nu = z - h
        nu[brows] = rel.wrap(nu[brows])
        keep = []
        for g in groups:
            Hg = H[g]
            S = Hg @ Pp @ Hg.T + R[np.ix_(g, g)]
            try:
                nis = float(nu[g] @ np.linalg.solve(S, nu[g]))
            except np.linalg.LinAlgError:
                nis = math.inf
            if nis <= gate * len(g):
                keep += g
            else:
                bad += 1
        if keep:
            Hs.append(H[keep]); Rs.append(R[np.ix_(keep, keep)]); nus.append(nu[keep])
    if not Hs:
        return x, P, 0, bad
    H = np.vstack(Hs)
    nu = np.concatenate(nus)
    m = len(nu)
    R = np.zeros((m, m))
    o = 0
    for B in Rs:
        R[o:o + len(B), o:o + len(B)] = B
        o += len(B)
    zl = H @ x[:3] + nu
    xn, Pn, st, _ = co.fusion_kernel(fusion)(x, P, zl, H, R, wrap_theta=False)
    if st != co.OK:
        return x, P, 0, bad
    return xn, Pn, m, bad
