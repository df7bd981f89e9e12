"""Layouts of the vector ports that cross systems (one place; see :mod:`evloc_drake.layouts`).

Readers of logs and ports (``cli.py``, the bridge, tests) index by these names, e.g.
``r.stats[-1, FILTER_STATS.global_corrections]`` or ``reply[REPLY.T_ss]``.
"""
from evloc_drake.layouts import Layout

__all__ = ["declare_state_outputs", "REPLY", "REPLY_FIELDS", "REPLY_SIZE", "POSE_VELOCITY", "FILTER_STATS", "LINK_STATS",
           "DIFFERENTIAL_STATE", "ACKERMANN_STATE",
           "MEASUREMENT", "CAMERA_FRAME", "GPS_FIX"]

#: ``global_reply``: the link's last delivered reply; ``seq`` grows by one per delivered reply. ``T_age``
#: (measurement age when the reply leaves the server) and ``T_hold`` (how long the server held the
#: request) are the server's stamps (models/request_timing.py); 0 means "not stamped"
REPLY = Layout("GlobalReply", ("seq", "x", "y", "theta", "T_cam", "T_ss", "t_reply", "R_xx", "R_yy", "R_tt",
                               "n_sat", "vx_e", "vy_e", "x_ev", "y_ev", "valid", "t_capture", "T_age", "T_hold"))
REPLY_FIELDS = REPLY.fields
REPLY_SIZE = REPLY.size

#: the filter's ``pose_velocity`` output (world-frame velocity, for eq. 8.1 and the navigator)
POSE_VELOCITY = Layout("PoseVelocity", ("x", "y", "theta", "vx_W", "vy_W"))

#: the filter's ``stats`` output: counters of what it did and rejected, and the last reply it applied;
#: ``gated``: global fixes refused by the innovation gate, ``reinit``: kidnap re-initialisations
FILTER_STATS = Layout("FilterStats", ("local_steps", "rejected_z_v", "rejected_u", "rejected_global",
                                      "global_corrections", "last_seq", "gated", "reinit"))

#: the link's ``link_stats`` output
LINK_STATS = Layout("LinkStats", ("requests", "lost", "delivered", "bytes", "invalid", "outstanding"))

#: the plants' ``state`` outputs (the true x, logged as ``truth``)
DIFFERENTIAL_STATE = Layout("DifferentialState", ("x", "y", "theta", "v", "w"))
ACKERMANN_STATE = Layout("AckermannState", ("x", "y", "theta", "vx", "vy", "w"))

#: the generic global measurement (bridge and tests): every field a global sensor may send
MEASUREMENT = Layout("Measurement", ("x", "y", "theta", "valid", "t_capture", "T_proc", "R_xx", "R_yy", "R_tt",
                                     "n_sat"))
#: :class:`~evloc_drake.systems.sensors.OverheadCamera` ``frame`` (models.sensors.camera_frame)
CAMERA_FRAME = Layout("CameraFrame", ("x", "y", "theta", "T_cam", "frame_index", "t_frame"))
#: :class:`~evloc_drake.systems.sensors.Gps` ``fix`` (models.sensors.GpsModel.fix)
GPS_FIX = Layout("GpsFix", ("x", "y", "theta", "n_sat", "valid", "R_xx", "R_yy", "R_tt", "t_fix"))


def declare_state_outputs(system, outputs):
    """For each ``(name, initial value)``: one discrete-state group of ``system`` and a state output port of
    that name over it. Returns the groups' indices as ints, in order (an update reads its state through
    them; a DiscreteStateIndex argument costs ~0.5 us more per call than an int)."""
    indices = []
    for name, value in outputs:
        index = system.DeclareDiscreteState(value)
        system.DeclareStateOutputPort(name, index)
        indices.append(int(index))
    return indices
