"""Build the event-based localization diagram by hand, simulate it and plot it.

    python examples/build_by_hand.py [--duration 180] [--ra-lim 0.5] [--out out/example.png]

The same systems `evloc run` wires from YAML, connected explicitly: a differential NXT driven by
its navigator, the NXT sensor suite, the cascade KF (Alg. 12, "KF2s4m"), the R_A event with the
abrupt-motion gate, the Bluetooth link and the overhead camera.
"""
import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import DiagramBuilder  # noqa: E402
from pydrake.systems.primitives import LogVectorOutput  # noqa: E402

from evloc_drake.estimation.qr_tables import default_qr  # noqa: E402
from evloc_drake.estimation.variants import make_filter  # noqa: E402
from evloc_drake.models import navigation, params  # noqa: E402
from evloc_drake.models.sensors import CameraConfig, EncoderConfig  # noqa: E402
from evloc_drake.systems.filters import LocalizationFilter  # noqa: E402
from evloc_drake.systems.link import GlobalSensorLink, LinkTiming, MeasurementLayout  # noqa: E402
from evloc_drake.systems.navigation import WaypointNavigator  # noqa: E402
from evloc_drake.systems.ports import FILTER_STATS  # noqa: E402
from evloc_drake.systems.plants import DifferentialPlant  # noqa: E402
from evloc_drake.systems.sensors import NxtSensorSuite, OverheadCamera  # noqa: E402
from evloc_drake.systems.triggers import AbruptMotionInhibit, EllipseAreaTrigger  # noqa: E402


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--ra-lim", type=float, default=0.5)
    ap.add_argument("--out", default="out/example.png")
    ns = ap.parse_args(argv)
    Ts = params.TS
    robot = params.DIFFERENTIAL_NXT
    path = navigation.make_path("square", size=2.0)
    x0 = navigation.path_start_pose(path)

    b = DiagramBuilder()
    plant = b.AddNamedSystem("plant", DifferentialPlant(robot, Ts=Ts, initial_pose=x0))
    suite = b.AddNamedSystem("sensors", NxtSensorSuite(robot, "differential", Ts, seed=1,
                                                       encoder=EncoderConfig(radius_error=0.01, track_error=0.02)))
    qr = default_qr("KF2s4m")
    kernel = make_filter("KF2s4m", robot, Ts)
    filt = b.AddNamedSystem("filter", LocalizationFilter(kernel, Ts, np.r_[x0, 0.0, 0.0], qr["P0"],
                                                         correction="simplified"))
    nav = b.AddNamedSystem("navigator", WaypointNavigator(path, "differential", robot, Ts, v_ref=0.14,
                                                          lookahead=0.15, lookahead_time=1.07, estimate_size=5))
    event = b.AddNamedSystem("event", EllipseAreaTrigger(robot.area, ns.ra_lim))
    gate = b.AddNamedSystem("abrupt_motion", AbruptMotionInhibit(2.0, 1.0, Ts))
    camera = b.AddNamedSystem("camera", OverheadCamera(seed=2, cfg=CameraConfig()))
    link = b.AddNamedSystem("link", GlobalSensorLink(LinkTiming.preset("bluetooth"), seed=3, Ts=Ts,
                                                     layout=MeasurementLayout.camera()))

    b.Connect(nav.GetOutputPort("pwm"), plant.GetInputPort("pwm"))
    for port in ("state", "wheel_angles", "wheel_accel"):
        b.Connect(plant.GetOutputPort(port), suite.GetInputPort(port))
    b.Connect(suite.GetOutputPort("z_v"), filt.GetInputPort("z_v"))
    b.Connect(suite.GetOutputPort("u"), filt.GetInputPort("u"))
    b.Connect(suite.GetOutputPort("z_enc"), nav.GetInputPort("wheel_speed"))
    b.Connect(filt.GetOutputPort("pose_velocity"), nav.GetInputPort("estimate"))     # navigate on the estimate
    b.Connect(filt.GetOutputPort("pose_covariance"), event.GetInputPort("pose_covariance"))
    b.Connect(event.GetOutputPort("request"), gate.GetInputPort("request"))
    b.Connect(nav.GetOutputPort("control_error"), gate.GetInputPort("control_error"))
    b.Connect(gate.GetOutputPort("request"), link.GetInputPort("request"))
    b.Connect(plant.GetOutputPort("pose"), camera.GetInputPort("true_pose"))
    b.Connect(camera.GetOutputPort("frame"), link.GetInputPort("measurement"))
    b.Connect(filt.GetOutputPort("pose_velocity"), link.GetInputPort("pose_velocity"))
    b.Connect(link.GetOutputPort("global_reply"), filt.GetInputPort("global_reply"))
    truth = LogVectorOutput(plant.GetOutputPort("pose"), b, Ts)
    est = LogVectorOutput(filt.GetOutputPort("pose_velocity"), b, Ts)
    ra = LogVectorOutput(event.GetOutputPort("ra"), b, Ts)
    diagram = b.Build()

    sim = Simulator(diagram)
    sim.AdvanceTo(ns.duration)
    ctx = sim.get_context()
    t = est.FindLog(ctx).sample_times()
    p_true = truth.FindLog(ctx).data().T
    p_est = est.FindLog(ctx).data().T
    stats = filt.GetOutputPort("stats").Eval(filt.GetMyContextFromRoot(ctx))
    err = np.hypot(*(p_est[2:, :2] - p_true[:-2, :2]).T)     # two-tick pipeline lag, see scenarios/world.py
    print(f"{ns.duration:g} s: {int(stats[FILTER_STATS.global_corrections])} global corrections, RMSE {np.sqrt(np.mean(err ** 2)):.4f} m")

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.5))
    a1.plot(p_true[:, 0], p_true[:, 1], "0.3", lw=0.8, label="true")
    a1.plot(p_est[:, 0], p_est[:, 1], "tab:blue", lw=0.8, label="estimate")
    a1.set_aspect("equal")
    a1.legend()
    a2.plot(t, ra.FindLog(ctx).data()[0], lw=0.8)
    a2.axhline(ns.ra_lim, color="k", ls="--", lw=0.8)
    a2.set_xlabel("t [s]")
    a2.set_ylabel("R_A")
    fig.tight_layout()
    import os
    os.makedirs(os.path.dirname(ns.out) or ".", exist_ok=True)
    fig.savefig(ns.out, dpi=100)
    print(f"plot written to {ns.out}")


if __name__ == "__main__":
    main()
