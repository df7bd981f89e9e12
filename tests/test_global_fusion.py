"""One global reply into the filter (estimation/global_fusion.py): delay modes, gate, motion noise."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.gating import InnovationGate, KidnapWarning
from evloc_drake.estimation.global_fusion import GlobalFusion, GlobalReply, MotionNoiseKernel
from evloc_drake.estimation.history import DelayedFusionHistory
from evloc_drake.estimation.variants import make_filter
from evloc_drake.models.odometry_error import DifferentialOdometryError
from evloc_drake.models.request_timing import camera_request

TS, V = 0.05, 0.14


def _drive(mode, correction="kalman", d=0.25, gate=None, kernel=None, y_offset=0.1, n_steps=200,
           fix_at=100, kidnap=0.0, n_fixes=1):
    """Straight line at V along x, perfect local sensors; the estimate starts y_offset off.
    A noise-free camera fix (latest protocol, one-way d) is requested at step fix_at (and every
    20 steps after for n_fixes); returns (error of the estimate at the end, fusion)."""
    k = kernel or make_filter("KF2s4m")
    x, P = k.initial_state(np.array([0.0, y_offset, 0.0, V, 0.0]))
    P[:3, :3] = np.diag([1e-2, 1e-2, 1e-4])
    hist = DelayedFusionHistory(k, 60, TS) if mode == "history" else None
    fus = GlobalFusion(k, correction, mode, P0_p=np.diag([1e-4, 1e-4, 1e-5]), R_p_default=np.diag([2.5e-5, 2.5e-5, 1e-4]),
                       gate=gate, history=hist)
    truth = lambda t: np.array([V * t, kidnap if t > 1.0 else 0.0, 0.0])   # noqa: E731
    pending = []
    z_v = np.array([V, 0.0, 0.0, 0.0])
    for i in range(n_steps):
        t = (i + 1) * TS
        x, P = k.local_step(x, P, np.zeros(2), z_v)
        if hist is not None:
            hist.push(t, x, P, np.zeros(2), z_v)
        if i >= fix_at and (i - fix_at) % 20 == 0 and (i - fix_at) // 20 < n_fixes:
            r = camera_request(t, d, d, fps=30.0, T_cam=0.05, protocol="latest")
            pending.append((r, (x[3] * math.cos(x[2]), x[3] * math.sin(x[2])), (x[0], x[1])))
        for item in list(pending):
            r, v_e, p_ev = item
            if t >= r.t_rx - 1e-9:
                pending.remove(item)
                rep = GlobalReply(truth(r.t_cap), None, v_e, p_ev, r.T_cam, r.T_ss, r.t_rx,
                                  t_capture=r.t_cap, T_age=r.T_age, T_hold=r.T_hold)
                x, P, _ = fus.apply(x, P, rep, t)
    t = n_steps * TS
    return float(np.hypot(*(x[:2] - truth(t)[:2]))), fus


@pytest.mark.parametrize("d", [0.05, 0.25, 0.5])
def test_history_is_exact_and_none_lags_by_velocity_times_age(d):
    e_hist, fus = _drive("history", d=d)
    e_none, _ = _drive("none", d=d)
    e_thesis, _ = _drive("thesis", d=d)
    assert fus.outcomes == {"applied": 1}
    age = d + 0.05 + 1 / 60                          # d_down + T_cam + the mean frame wait (latest protocol)
    # the (8.1)-free fusion is behind by V * age, scaled by the gain (P_p >> R: K ~ 1)
    assert e_none == pytest.approx(V * age, rel=0.25)
    assert e_hist < 0.1 * e_none + 1e-3
    assert e_thesis < e_none
    # (8.1) under the latest protocol is off by V (T_cam/2 + w) ~ 4-8 mm
    assert 0.002 < e_thesis < 0.012


def test_simplified_history_resets_pose_at_capture_instant():
    e, fus = _drive("history", correction="simplified", d=0.3)
    assert e < 1e-3 and fus.outcomes == {"applied": 1}
    e_82, _ = _drive("thesis", correction="simplified", d=0.3)
    assert 0.002 < e_82 < 0.012                      # (8.2)'s dT is off by T_cam/2 + w


def test_kidnap_recovered_through_the_fusion():
    with pytest.warns(KidnapWarning):
        e, fus = _drive("history", gate=InnovationGate(recover_after=3), y_offset=0.0, kidnap=1.0,
                        n_fixes=5, n_steps=260)
    assert fus.outcomes.get("gated") == 2 and fus.outcomes.get("reinit") == 1
    assert fus.outcomes.get("applied") == 2
    assert e < 0.01
    # without the gate the fixes are fused as they come (and also fix the pose here), with it
    # and no recovery the robot stays lost
    e_locked, fus2 = _drive("history", gate=InnovationGate(recover_after=0), y_offset=0.0, kidnap=1.0,
                            n_fixes=5, n_steps=260)
    assert fus2.outcomes == {"gated": 5} and e_locked > 0.9


def test_invalid_replies_are_counted():
    k = make_filter("KF2s4m")
    x, P = k.initial_state(np.zeros(5))
    fus = GlobalFusion(k, "kalman", "thesis")
    bad = [GlobalReply(np.array([math.nan, 0, 0]), None, (0, 0), (0, 0), 0.05, 0.1, 1.0),
           GlobalReply(np.zeros(3), np.array([-1.0, 1, 1]), (0, 0), (0, 0), 0.05, 0.1, 1.0),
           GlobalReply(np.zeros(3), None, (0, 0), (0, 0), 0.05, math.inf, 1.0),
           GlobalReply(np.zeros(3), None, (0, 0), (0, 0), 0.05, 0.1, 1.0, valid=False)]
    for r in bad:
        x2, P2, out = fus.apply(x, P, r, 1.0)
        assert out == "invalid" and x2 is x
    assert fus.outcomes == {"invalid": 4}
    with pytest.raises(ValueError):
        GlobalFusion(k, "kalman", "history")


def test_motion_noise_grows_with_distance_not_time():
    # sensor-level local noise (not Table 8.1's), so the velocity uncertainty is small
    base = make_filter("KF2s4m", qr={"Q": [1e-8, 1e-8, 1e-8, 1e-6, 1e-5], "R_v": [1e-4, 1e-3, 4e-4, 0.06]})
    k = MotionNoiseKernel(base, DifferentialOdometryError())
    x, P = k.initial_state(np.zeros(5))
    still = np.array([0.0, 0.0, 0.0, 0.0])
    for _ in range(200):
        x, P = k.local_step(x, P, np.zeros(2), still)
    x2, P2 = k.initial_state(np.zeros(5))
    k.reset()
    moving = np.array([0.14, 0.0, 0.0, 0.0])
    for _ in range(200):
        x2, P2 = k.local_step(x2, P2, np.zeros(2), moving)
    P0 = k.initial_state(np.zeros(5))[1]
    still_growth = np.trace(P[:2, :2] - P0[:2, :2])
    moving_growth = np.trace(P2[:2, :2] - P0[:2, :2])
    assert still_growth < 1e-5
    assert moving_growth > 10 * still_growth
    # after 1.4 m straight with a 1 % radius prior, the along-track std is at least 1.4 cm
    assert math.sqrt(P2[0, 0]) > 0.014
    assert np.any(k.S != 0)


def test_adaptive_noise_kernel_hooks():
    # the fusion fuses a fix with beta R_p and feeds every innovation to the adaptation; a history
    # replay does not count the replayed local measurements twice (tests/test_adaptive_noise.py: the math)
    from evloc_drake.estimation.global_fusion import AdaptiveNoiseKernel
    k = AdaptiveNoiseKernel(make_filter("KF2s4m"))
    ref = make_filter("KF2s4m")
    k.adapter.scale.beta = k.adapter.heading.beta = 4.0     # position and heading scales
    x, P = k.initial_state(np.array([0.0, 0.0, 0.0, V, 0.0]))
    P[:3, :3] = np.diag([1e-2, 1e-2, 1e-4])
    R = np.diag([1e-4, 1e-4, 1e-5])
    fus = GlobalFusion(k, "kalman", "none", R_p_default=R)
    rep = GlobalReply(np.array([0.05, 0.0, 0.01]), None, (V, 0.0), (0.0, 0.0), 0.05, 0.1, 1.0)
    x2, P2, outcome = fus.apply(x, P, rep, 1.0)
    xr, Pr = ref.global_correct(x, P, np.array([0.05, 0.0, 0.01]), 4.0 * R)
    assert outcome == "applied" and k.adapter.scale.count == 1
    np.testing.assert_allclose(P2, Pr, rtol=1e-12)
    np.testing.assert_allclose(x2, xr, rtol=1e-12)
    hs = k.adapter.heading                                   # the heading correction, for its re-run filter
    assert hs._buf[0, 5] == 1.0 and x2[2] - x[2] > 0.005 and hs._buf[0, 4] == pytest.approx(x2[2] - x[2], rel=1e-12) and not hs.pending
    hist = DelayedFusionHistory(k, 60, TS)
    fus = GlobalFusion(k, "kalman", "history", R_p_default=R, history=hist)
    z_v = np.array([V, 0.0, 0.0, 0.0])
    for i in range(30):
        x, P = k.local_step(x, P, np.zeros(2), z_v)
        hist.push((i + 1) * TS, x, P, np.zeros(2), z_v)
    steps = k.adapter.r_est.steps
    rep = GlobalReply(np.array([0.5 * V, 0.0, 0.0]), None, (V, 0.0), (0.0, 0.0), 0.05, 0.1, 30 * TS,
                      T_age=1.0, T_hold=0.0)
    fus.apply(x, P, rep, 30 * TS)
    assert hist.replayed_steps > 0 and k.adapter.r_est.steps == steps
    with pytest.raises(ValueError):
        AdaptiveNoiseKernel(make_filter("EKF5s4m"))


def test_motion_noise_kernel_carries_heading_into_position():
    """KF2s4m's NXT form skips A_p P_p A_p^T; the motion kernel propagates it and drops (5.42)'s white P_v:
    on a straight leg a heading std s gives a cross-track std s * distance (hand-computed)."""
    base = make_filter("KF2s4m", qr={"Q": [1e-7, 1e-7, 1e-7, 2.5e-4, 1e-2]})     # the motion profile's floor
    silent = DifferentialOdometryError(k_wheel=0.0, sigma_radius=0.0, sigma_track=0.0)   # Q_k = 0
    k = MotionNoiseKernel(base, silent)
    assert k.owns_pose_covariance
    x, P = k.initial_state(np.array([0.0, 0.0, 0.0, V, 0.0]))
    s_th, n = 0.02, 400
    P[:3, :3] = np.diag([0.0, 0.0, s_th ** 2])
    z_v = np.array([V, 0.0, 0.0, 0.0])
    for _ in range(n):
        x, P = k.local_step(x, P, np.zeros(2), z_v)
    dist = float(x[0])
    assert dist == pytest.approx(n * TS * V, rel=0.05)
    q = base.Q_p[0, 0]                                 # the time-based floor, n steps of it
    q_th = base.Q_p[2, 2]                              # heading floor: n q_th D^2 / 3 more
    assert P[1, 1] == pytest.approx((s_th ** 2 + n * q_th / 3) * dist ** 2 + n * q, rel=0.01)
    assert P[0, 0] == pytest.approx(n * q, rel=1e-6)    # no (5.42) A_pv P_v A_pv^T term
    assert P[2, 2] == pytest.approx(s_th ** 2 + n * base.Q_p[2, 2], rel=1e-9)
    # the bare kernel (NXT form) leaves the cross-track variance at the time floor plus (5.42)
    xb, Pb = base.initial_state(np.array([0.0, 0.0, 0.0, V, 0.0]))
    Pb[:3, :3] = np.diag([0.0, 0.0, s_th ** 2])
    for _ in range(n):
        xb, Pb = base.local_step(xb, Pb, np.zeros(2), z_v)
    assert Pb[1, 1] < 0.1 * P[1, 1]


def test_motion_noise_kernel_predict_only_step_keeps_the_velocity_uncertainty():
    """Without a velocity measurement the pose is driven by the predicted velocity: (5.42)'s
    A_pv P_v A_pv^T is added (hand-computed at theta = 0); with one it is not."""
    base = make_filter("KF2s4m", qr={"Q": [1e-7, 1e-7, 1e-7, 2.5e-4, 1e-2]})
    k = MotionNoiseKernel(base, DifferentialOdometryError(k_wheel=0.0, sigma_radius=0.0, sigma_track=0.0))
    x, P = k.initial_state(np.array([0.0, 0.0, 0.0, V, 0.0]))
    P[:3, :3] = 0.0
    P[3:, 3:] = np.diag([1e-3, 4e-3])
    _, Pm = k.local_step(x, P.copy(), np.zeros(2), np.array([V, 0.0, 0.0, 0.0]))
    _, Pp = k.local_step(x, P.copy(), np.zeros(2), None)
    _, Pn = k.local_step(x, P.copy(), np.zeros(2), np.array([V, math.nan, 0.0, 0.0]))
    q = base.Q_p[0, 0]
    assert Pm[0, 0] == pytest.approx(q, rel=1e-9)
    # the velocity follows the Gauss-Markov model toward rest (missing_velocity) and the pose integrates
    # its white-equivalent covariance, white_gain x the predicted P_v (P_v + Q_v, decayed, + q)
    mv = base.missing_velocity
    pv = (1e-3 + 2.5e-4) * mv.phi ** 2 + mv.q[0]
    pw = (4e-3 + 1e-2) * mv.phi ** 2 + mv.q[1]
    assert Pp[3, 3] == pytest.approx(pv, rel=1e-9) and Pp[4, 4] == pytest.approx(pw, rel=1e-9)
    assert Pp[0, 0] == pytest.approx(TS ** 2 * mv.white_gain * pv + q, rel=1e-9)
    assert Pp[2, 2] == pytest.approx(TS ** 2 * mv.white_gain * pw + base.Q_p[2, 2], rel=1e-9)
    np.testing.assert_allclose(Pn[:3, :3], Pp[:3, :3], rtol=1e-12)     # a NaN reading is no measurement
