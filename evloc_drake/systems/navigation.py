"""WaypointNavigator: look-ahead waypoint following + motor PID as one periodic LeafSystem.

Thesis §8.1.4 (Fig. 8.3, L13246-13279): every Ts the robot takes its own pose estimate x_k,p,
finds the nearest stored waypoint, adds a constant look-ahead distance along the path, computes the
wheel-speed references Omega_k with pure pursuit [42], and the motor PID loops produce the PWM
commands U_k. The PID error (rad/s) is exported for the abrupt-motion guard (|e| > 2, L13423).

The robot navigates on its *estimate* (connect a filter's ``pose``/``estimate``), or on the true
pose for plant/controller tests.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from evloc_drake.layouts import Layout
from evloc_drake.models.navigation import (PidGains, lookahead_distance, lookahead_target, path_spacing,
                                           pid_step_scalar, pure_pursuit_ackermann,
                                           pure_pursuit_differential)
from evloc_drake.models.params import ACKERMANN_NXT, DIFFERENTIAL_NXT, TS
from evloc_drake.models.sensors import ACKERMANN_STEER_GEAR
from evloc_drake.systems.ports import declare_state_outputs

__all__ = ["WaypointNavigator", "PROGRESS"]

#: the navigator's ``progress`` output: unwrapped waypoint index and the look-ahead target
PROGRESS = Layout("Progress", ("waypoint", "target_x", "target_y"))


class WaypointNavigator(LeafSystem):
    """Path follower for the differential or the Ackermann NXT.

    Args:
        path: (N, 2) closed, uniformly sampled waypoints (``models.navigation.make_path``).
        mode: "differential" or "ackermann".
        params: robot parameters assumed by the robot (wheel radius, track / wheelbase, max_steer).
        Ts: period (0.05 s).
        v_ref: cruise speed (m/s), default 0.13 (a 8 m lap in ~1 min, 30 laps in 30 min).
        lookahead: look-ahead distance (m), default 0.2; with ``lookahead_time`` > 0 the shortest one.
        lookahead_time: look-ahead time (s): the distance is ``max(lookahead, lookahead_time * v_ref)``
            (``models.navigation.lookahead_distance``); 0 (default) keeps ``lookahead`` fixed.
        gains: ``PidGains`` of the wheel-speed PIDs (rad/s -> PWM %).
        estimate_size: size of the ``estimate`` input (pose in its first 3 entries); 3 connects a
            ``pose`` port, 5/6/7 a filter ``estimate``.
        w_max: differential yaw-rate limit (rad/s).
        steer_gear: Ackermann steering angle per front-motor radian (assumed).
        k_steer: Ackermann steering position gain (1/s): w_front_ref = k_steer (phi_ref - phi)/gear.
        w_front_max: Ackermann front-motor speed reference limit (rad/s).
        initial_index: progress index at t = 0; None -> nearest waypoint to the initial estimate
            (global search at initialisation).
        window: forward search window (waypoints) of ``lookahead_target``.

    Inputs: ``estimate`` (estimate_size); ``wheel_speed``: differential (2) measured linear wheel
    speeds [v_L, v_R] (m/s, the suite's ``z_enc``); Ackermann (3) [vx_enc, phi_enc, w_front_enc]
    (the Ackermann suite's ``z_enc``).

    Outputs (discrete state, updated every Ts): ``pwm`` (2) differential [left, right], Ackermann
    [rear drive, front steering motor] in %; ``control_error`` (1): differential
    max(|e_L|, |e_R|), Ackermann |e_f| (the front-motor PID error, as in the thesis's guard);
    ``pid_error`` (2) the signed errors; ``progress`` (3) [unwrapped waypoint index, target x,
    target y].
    """

    def __init__(self, path, mode: str = "differential", params=None, Ts: float = TS,
                 v_ref: float = 0.13, lookahead: float = 0.2, gains: PidGains = PidGains(),
                 estimate_size: int = 3, w_max: float = 1.5,
                 steer_gear: float = ACKERMANN_STEER_GEAR, k_steer: float = 2.0,
                 w_front_max: float = 3.0, initial_index: int | None = None,
                 window: int | None = None, lookahead_time: float = 0.0):
        super().__init__()
        if mode not in ("differential", "ackermann"):
            raise ValueError(f"mode must be 'differential' or 'ackermann', got {mode!r}")
        self.mode = mode
        self.path = np.ascontiguousarray(path, dtype=float)
        self.Ts = float(Ts)
        self.v_ref = float(v_ref)
        self.lookahead = lookahead_distance(v_ref, lookahead, lookahead_time)
        self.gains = gains
        self._spacing = path_spacing(self.path)
        self._window = window
        self._w_max = float(w_max)
        if params is None:
            params = DIFFERENTIAL_NXT if mode == "differential" else ACKERMANN_NXT
        self.params = params
        self._r = float(params.wheel_radius)
        if mode == "differential":
            self._b = float(params.wheel_track)
            nw = 2
        else:
            self._l = float(params.wheelbase)
            self._ms = float(params.max_steer)
            self._g = float(steer_gear)
            self._ks = float(k_steer)
            self._wfm = float(w_front_max)
            nw = 3
        self._in_est = self.DeclareVectorInputPort("estimate", int(estimate_size))
        self._in_ws = self.DeclareVectorInputPort("wheel_speed", nw)
        # pid_error: the signed PID errors (= the previous error of the next step)
        self._i_pwm, self._i_err, self._i_pid_error, self._i_progress = declare_state_outputs(self, (
            ("pwm", np.zeros(2)), ("control_error", np.zeros(1)), ("pid_error", np.zeros(2)),
            ("progress", np.array([float(initial_index or 0), self.path[0, 0], self.path[0, 1]]))))
        self._i_integrators = int(self.DeclareDiscreteState(2))   # PID integrators
        if initial_index is None:
            self.DeclareInitializationDiscreteUpdateEvent(self._init_index)
        self.DeclarePeriodicDiscreteUpdateEvent(
            self.Ts, 0.0, self._update_diff if mode == "differential" else self._update_ack)

    def _init_index(self, context, ds):
        ds.SetFrom(context.get_discrete_state())
        p = self._in_est.Eval(context)
        d = self.path - p[:2]
        j = int(np.argmin(np.einsum("ij,ij->i", d, d)))
        ds.set_value(self._i_progress, np.array((float(j), self.path[j, 0], self.path[j, 1])))

    def _target(self, context, pose):
        last = int(context.get_discrete_state(self._i_progress).GetAtIndex(PROGRESS.waypoint))
        t, idx = lookahead_target(self.path, pose, self.lookahead, last, self._window,
                                  self._spacing)
        return float(t[0]), float(t[1]), idx

    def _update_diff(self, context, ds):
        pose = self._in_est.Eval(context)[:3].tolist()
        vLm, vRm = self._in_ws.Eval(context).tolist()
        tx, ty, idx = self._target(context, pose)
        vL, vR = pure_pursuit_differential(pose, (tx, ty), self.v_ref, self._b, self._w_max)
        dst = context.get_discrete_state()
        iL, iR = dst.get_vector(self._i_integrators).get_value().tolist()
        eLp, eRp = dst.get_vector(self._i_pid_error).get_value().tolist()
        r, g, Ts = self._r, self.gains, self.Ts
        uL, iL, eL = pid_step_scalar(iL, eLp, vL / r, vLm / r, Ts, g)
        uR, iR, eR = pid_step_scalar(iR, eRp, vR / r, vRm / r, Ts, g)
        ds.set_value(self._i_pwm, np.array((uL, uR)))
        ds.set_value(self._i_err, np.array((max(abs(eL), abs(eR)),)))
        ds.set_value(self._i_pid_error, np.array((eL, eR)))
        ds.set_value(self._i_progress, np.array((float(idx), tx, ty)))
        ds.set_value(self._i_integrators, np.array((iL, iR)))

    def _update_ack(self, context, ds):
        pose = self._in_est.Eval(context)[:3].tolist()
        vxm, phim, wfm = self._in_ws.Eval(context).tolist()
        tx, ty, idx = self._target(context, pose)
        v, steer = pure_pursuit_ackermann(pose, (tx, ty), self.v_ref, self._l, self._ms)
        wf_ref = self._ks * (steer - phim) / self._g
        lim = self._wfm
        wf_ref = lim if wf_ref > lim else (-lim if wf_ref < -lim else wf_ref)
        dst = context.get_discrete_state()
        ir, if_ = dst.get_vector(self._i_integrators).get_value().tolist()
        erp, efp = dst.get_vector(self._i_pid_error).get_value().tolist()
        r, g, Ts = self._r, self.gains, self.Ts
        ur, ir, er = pid_step_scalar(ir, erp, v / r, vxm / r, Ts, g)
        uf, if_, ef = pid_step_scalar(if_, efp, wf_ref, wfm, Ts, g)
        ds.set_value(self._i_pwm, np.array((ur, uf)))
        ds.set_value(self._i_err, np.array((abs(ef),)))
        ds.set_value(self._i_pid_error, np.array((er, ef)))
        ds.set_value(self._i_progress, np.array((float(idx), tx, ty)))
        ds.set_value(self._i_integrators, np.array((ir, if_)))
