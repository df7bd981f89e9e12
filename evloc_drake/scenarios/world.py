"""The simulated world around the estimator: plant, NXT sensor suite, navigator, global sensor.

Pipeline timing: every system updates at t_k = k Ts. The plant's state after its update at t_k is
the pose at t_{k+1}; the sensor suite latches, at t_k, what the robot's sensors read over
[t_{k-1}, t_k]; the filter, at t_k, fuses what the suite latched one tick earlier. The filter's
estimate after t_k is therefore the pose at t_{k-1}, and :data:`ESTIMATE_LAG` (2 samples) aligns the
logged truth with it for the metrics. During an update at t_k every system reading the plant sees the
pose at t_k. The global sensor sees the true pose at its capture instant t_cap (the newest camera frame
processed when the request reaches the server, or the GPS fix epoch): the link records the plant pose
every tick and samples the sensor's ``sampler`` at t_cap (:mod:`evloc_drake.systems.timed_link`; timing
diagram in :mod:`evloc_drake.models.request_timing`). A request decided at tick t_k rests on the
estimate of t_{k-2} (``ESTIMATE_LAG``), which is the request's instant t_req.
"""
from dataclasses import dataclass
from typing import Callable, Dict

from evloc_drake.estimation.variants import get_variant
from evloc_drake.models import navigation as nav
from evloc_drake.models import sensors as sensor_models
from evloc_drake.scenarios.config import Scenario
from evloc_drake.systems.link import MeasurementLayout
from evloc_drake.systems.navigation import WaypointNavigator
from evloc_drake.systems.plants import AckermannPlant, DifferentialPlant
from evloc_drake.systems.sensors import Gps, NxtSensorSuite, OverheadCamera
from evloc_drake.registry import Registry
from evloc_drake.systems.timed_link import CameraSampler, GpsSampler

ESTIMATE_LAG = 2


@dataclass
class World:
    systems: dict
    truth_port: object
    measurement_port: object
    layout: MeasurementLayout
    n_sat_port: object = None
    global_sensor: str = None          # key of the global sensor in ``systems``
    sampler: object = None             # the sensor sampled at a capture instant (the causal link), or None

    def connect(self, b, est, kernel):
        """Wire the world to the estimator sub-diagram ``est`` of ``kernel`` (a FilterKernel)."""
        plant, suite, navi = self.systems["plant"], self.systems["sensors"], self.systems["navigator"]
        b.Connect(navi.GetOutputPort("pwm"), plant.GetInputPort("pwm"))
        b.Connect(plant.GetOutputPort("state"), suite.GetInputPort("state"))
        b.Connect(plant.GetOutputPort("wheel_angles"), suite.GetInputPort("wheel_angles"))
        b.Connect(plant.GetOutputPort("wheel_accel"), suite.GetInputPort("wheel_accel"))
        b.Connect(suite.GetOutputPort("z_enc"), navi.GetInputPort("wheel_speed"))
        b.Connect(est.GetOutputPort("pose_velocity"), navi.GetInputPort("estimate"))
        if kernel.uses_encoders_only:
            b.Connect(suite.GetOutputPort("z_enc"), est.GetInputPort("z_v"))
        else:
            b.Connect(suite.GetOutputPort("z_v"), est.GetInputPort("z_v"))
        if kernel.u_dim > 0:
            b.Connect(suite.GetOutputPort("u"), est.GetInputPort("u"))
        if est.HasInputPort("control_error"):
            b.Connect(navi.GetOutputPort("control_error"), est.GetInputPort("control_error"))
        if est.HasInputPort("n_sat"):
            b.Connect(self.n_sat_port, est.GetInputPort("n_sat"))
        if self.global_sensor is not None:
            b.Connect(plant.GetOutputPort("pose"), self.systems[self.global_sensor].GetInputPort("true_pose"))


def sensor_configs(scenario: Scenario):
    s, r = scenario.sensors, scenario.robot
    enc = sensor_models.EncoderConfig(counts_per_rev=s.encoder_counts_per_rev, radius_error=r.wheel_radius_error,
                          track_error=r.track_error)
    gyro = sensor_models.GyroConfig(sigma=s.gyro_noise, bias=s.gyro_bias, bias_rw=s.gyro_bias_walk)
    deg = 57.29577951308232
    compass = sensor_models.CompassConfig(sigma_deg=s.compass_noise * deg,
                              distortion_deg=(s.compass_distortion * deg, 0.5 * s.compass_distortion * deg))
    b = s.accel_bias
    accel = sensor_models.AccelConfig(sigma=s.accel_noise, bias=(b, b, b, b))
    cam = sensor_models.CameraConfig(fps=s.camera_fps, sigma_xy=s.camera_noise_xy, sigma_theta=s.camera_noise_theta,
                         t_cam_mean=s.camera_T_cam, t_cam_jitter=s.camera_T_cam_jitter)
    gps = sensor_models.GpsConfig(rate=s.gps_rate, sigma_xy_ref=s.gps_noise, n_sat_mean=s.gps_nsat_mean,
                      outage_every=1.0 / s.gps_outage_rate if s.gps_outage_rate > 0 else 1e12,
                      bias_amp=s.gps_bias)
    return enc, gyro, compass, accel, cam, gps


def make_world(scenario: Scenario) -> World:
    from evloc_drake.scenarios.builder import robot_params
    true_p = robot_params(scenario, assumed=False)
    assumed_p = robot_params(scenario, assumed=True)
    enc, gyro, compass, accel, _, _ = sensor_configs(scenario)
    seed = int(scenario.seed)
    n = scenario.navigation
    path = reference_path(scenario)
    x0 = start_pose(scenario)
    kind = scenario.robot.kind
    Ts = scenario.Ts
    if kind == "differential":
        plant = DifferentialPlant(true_p, Ts=Ts, initial_pose=x0, wheel_slip=scenario.robot.wheel_slip,
                                  seed=seed * 7919 + 17)
        suite = NxtSensorSuite(true_p, "differential", Ts, seed, encoder=enc, gyro=gyro, compass=compass,
                               accel=accel)
    else:
        plant = AckermannPlant(true_p, Ts=Ts, initial_pose=x0)
        suite = NxtSensorSuite(true_p, "ackermann", Ts, seed, encoder=enc, gyro=gyro, compass=compass,
                               accel=accel, slip=get_variant(scenario.filter.name).slip_sensors,
                               steer_offset=scenario.robot.steer_offset)
    navi = WaypointNavigator(path, mode=kind, params=assumed_p, Ts=Ts, v_ref=n.speed, lookahead=n.lookahead,
                             lookahead_time=n.lookahead_time, estimate_size=5)
    systems = {"plant": plant, "sensors": suite, "navigator": navi}
    meas, layout, nsat, kind = None, None, None, None
    if scenario.global_sensor != "none":
        kind = get_global_sensor(scenario.global_sensor)
        sensor = kind.make(scenario)
        systems[kind.name] = sensor
        meas, layout = sensor.GetOutputPort(kind.output), kind.layout()
        nsat = sensor.GetOutputPort("n_sat") if kind.n_sat else None
        sampler = kind.sampler(scenario) if kind.sampler is not None else None
    else:
        sampler = None
    return World(systems, plant.GetOutputPort("state"), meas, layout, nsat, kind and kind.name, sampler)


@dataclass(frozen=True)
class GlobalSensorKind:
    """A global pose sensor the link can ask: ``make(scenario)`` -> a system with input ``true_pose`` (3) and
    output ``output``, laid out as ``layout()`` says; ``n_sat``: it also outputs ``n_sat`` (1), and the
    estimator then gates its requests on N_sat > trigger.n_sat_min. ``sampler(scenario)``: the same sensor
    as an object with ``capture(t_srv)`` and ``measure(pose, t_cap, key)``
    (:class:`~evloc_drake.systems.timed_link.CameraSampler`), so the link samples it at its capture
    instant; without one the link samples ``output`` when the request is sent. ``heading_sigma(scenario)``:
    the fix's heading sigma [rad], None for a fix without heading (the budget trigger's turn guard,
    ``trigger.turn_sigma: 0``); a kind without it needs ``trigger.turn_sigma`` set with that guard on."""
    name: str
    make: Callable[[Scenario], object]
    output: str
    layout: Callable[[], MeasurementLayout]
    n_sat: bool = False
    sampler: Callable[[Scenario], object] = None
    heading_sigma: Callable[[Scenario], object] = None


#: ``global_sensor`` name -> kind ("none" is always allowed: no global sensor, local-only filter)
GLOBAL_SENSORS: Dict[str, GlobalSensorKind] = Registry("global_sensor")


def register_global_sensor(kind: GlobalSensorKind, replace: bool = False) -> GlobalSensorKind:
    if kind.name == "none":
        raise ValueError("global_sensor 'none' is reserved (no global sensor)")
    return GLOBAL_SENSORS.register(kind.name, kind, replace)


def get_global_sensor(name: str) -> GlobalSensorKind:
    return GLOBAL_SENSORS.lookup(name)


def global_sensor_names():
    return tuple(GLOBAL_SENSORS) + ("none",)


# the samplers use the same seeds and noise streams as the systems (same numbers)
register_global_sensor(GlobalSensorKind(
    "camera", lambda sc: OverheadCamera(int(sc.seed) * 7919 + 11, sensor_configs(sc)[4]), "frame",
    MeasurementLayout.camera,
    sampler=lambda sc: CameraSampler(sensor_configs(sc)[4], int(sc.seed) * 7919 + 11, protocol="latest"),
    heading_sigma=lambda sc: sensor_configs(sc)[4].sigma_theta))
register_global_sensor(GlobalSensorKind(
    "gps", lambda sc: Gps(int(sc.seed) * 7919 + 13, sensor_configs(sc)[5]), "fix", MeasurementLayout.gps,
    n_sat=True, sampler=lambda sc: GpsSampler(sensor_configs(sc)[5], int(sc.seed) * 7919 + 13),
    heading_sigma=lambda sc: sensor_configs(sc)[5].sigma_theta_ref))


def reference_path(scenario: Scenario):
    n = scenario.navigation
    return nav.make_path(n.path, size=n.size, centre=_centre(n))


def start_pose(scenario: Scenario):
    """The robot's start pose: ``robot.x0``, or, when it is left at its default, the path's start
    heading along the path (both the plant and the estimator start there)."""
    x0 = [float(v) for v in scenario.robot.x0]
    if x0 == [0.25, 0.25, 0.0]:
        x0 = [float(v) for v in nav.path_start_pose(reference_path(scenario))]
    return x0


def _centre(n):
    return None if not n.origin else (n.origin[0] + 0.5 * n.size, n.origin[1] + 0.5 * n.size)
