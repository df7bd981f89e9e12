"""ROS bag loader and the robot_localization bag replays.

The geometry helpers are tested on synthetic data always; the bag tests need ``rosbags`` and the
bags (``$EVLOC_DATA/robot_localization`` or ``shared/data/robot_localization`` found walking up from
the repository) and are skipped with the reason otherwise.

What the bag tests assert, and why (numbers from benchmarks/robot_localization_bags.py):
* robot_localization's test configurations fuse the IMU *orientation* (roll, pitch, yaw) as an
  absolute heading.  Our fusion doing the same (heading-only global correction at every IMU sample)
  ends 0.24 m (test1, tolerance 1.0452) and 0.02 m (test2, tolerance 0.1383) from their EKF.
* With rates only (odometry v, w + gyro) our test1 endpoint is 84 m from theirs: the Microstrain's
  orientation heading drifts by ~0.9 mrad/s against its own gyro (0.36 rad over the run), and the
  GPS sides with the gyro (RMSE vs held-out fixes 8.3 m for rates only vs 34 m for the orientation
  heading).  So the rates-only endpoint is not expected near theirs; we assert the GPS ordering.
* test2 rates only: 0.75 m (5.4x their tolerance), mostly from the Jackal's odometry yaw rate (it
  integrates to 35.7 rad against the gyro's 4.8 rad, yet its message covariance is 0.03); without
  that row 0.38 m (the rest is gyro vs orientation heading, up to 0.03 rad).  Asserted < 1 m.
"""
import math

import numpy as np
import pytest

from evloc_drake.data import rosbag as rb

EKF1 = (-40.0454, -76.9988, 1.0452)
UKF1 = (-39.7333, -76.9820, 1.2910)
EKF2 = (1.0206, 3.4292, 0.1383)


def _dist(xy, ref):
    return math.hypot(xy[0] - ref[0], xy[1] - ref[1])


# ----------------------------------------------------------------------------- synthetic


def test_estimate_base_from_imu_recovers_rotated_mounting():
    rng = np.random.default_rng(0)
    n = 3000
    t = np.arange(n) * 0.02
    w_true = 0.3 * np.sin(0.2 * t)
    v_true = 1.0 + 0.5 * np.sin(0.3 * t)
    a_fwd = np.gradient(v_true, t)
    R = rb.TEST1_R_BASE_IMU                      # base <- imu
    base_acc = np.column_stack([a_fwd, np.zeros(n), np.full(n, 9.81)])
    base_gyr = np.column_stack([np.zeros(n), np.zeros(n), w_true])
    acc = base_acc @ R + 0.05 * rng.standard_normal((n, 3))   # imu = R^T base
    gyr = base_gyr @ R + 0.01 * rng.standard_normal((n, 3))
    Rhat, info = rb.estimate_base_from_imu(gyr, acc, t, t, v_true, w_true)
    np.testing.assert_allclose(Rhat, R)
    assert info["up_axis"] == "+y" and info["forward_axis"] == "-z" and info["best_rate_axis"] == "+y"


def test_lla_to_enu_and_rigid_fit():
    lat0, lon0 = 42.3758, -71.1474
    dlat = 100.0 / 111_000.0
    enu = rb.lla_to_enu([lat0 + dlat, lat0], [lon0, lon0 + 100.0 / (111_000.0 * math.cos(math.radians(lat0)))],
                        [0.0, 0.0], lat0, lon0, 0.0)
    assert abs(enu[0, 1] - 100.0) < 0.6 and abs(enu[0, 0]) < 1e-6
    assert abs(enu[1, 0] - 100.0) < 0.6 and abs(enu[1, 1]) < 0.01
    rng = np.random.default_rng(1)
    src = rng.uniform(-20, 20, (50, 2))
    phi = 2.185
    Rm = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    dst = src @ Rm.T + np.array([1.5, -0.7])
    ph, c = rb.fit_rigid_2d(src, dst)
    assert abs(ph - phi) < 1e-9 and np.allclose(c, [1.5, -0.7])


# ----------------------------------------------------------------------------- real bags

_HAVE = rb.rosbags_available()
BAG1 = rb.find_bag("test1.bag")
BAG2 = rb.find_bag("test2.bag")
needs1 = pytest.mark.skipif(not _HAVE or BAG1 is None,
                            reason="needs rosbags and robot_localization/test1.bag (set EVLOC_DATA or "
                                   "place shared/data beside the repo)" if _HAVE else "rosbags not installed")
needs2 = pytest.mark.skipif(not _HAVE or BAG2 is None,
                            reason="needs rosbags and robot_localization/test2.bag (set EVLOC_DATA or "
                                   "place shared/data beside the repo)" if _HAVE else "rosbags not installed")


@pytest.fixture(scope="module")
def bag1():
    return rb.load_odom_imu_gps(BAG1)


@pytest.fixture(scope="module")
def bag2():
    return rb.load_odom_imu_gps(BAG2)


@needs1
def test_load_test1(bag1):
    d = bag1
    assert (len(d.odom_t), len(d.imu_t), len(d.gps_t)) == (3952, 11865, 989)
    assert 394.0 < d.duration < 396.0
    # the mounting found from gravity + odometry is the launch file's base_link -> imu_link
    np.testing.assert_allclose(d.R_base_imu, rb.TEST1_R_BASE_IMU)
    assert d.mounting["up_axis"] == "+y" and d.mounting["best_rate_axis"] == "+y"
    assert np.allclose(d.odom_var_v, 1e-3) and np.allclose(d.odom_var_w, 0.03)
    assert np.allclose(d.imu_var_w, 4e-4)
    assert np.all(d.gps_status >= 0) and np.all(d.gps_cov[:, 0, 0] >= 0.64)   # HDOP-scaled, per fix
    assert abs(np.degrees(np.mean(d.imu_pitch))) < 3 and abs(np.degrees(np.mean(d.imu_roll))) < 3


@needs1
def test_test1_endpoint_vs_robot_localization(bag1):
    hd = rb.fuse(bag1, "KF2s3m", heading=True, timing=False)["pose"][-1]
    assert _dist(hd, EKF1) <= EKF1[2]
    assert _dist(hd, UKF1) <= UKF1[2]
    ek = rb.fuse(bag1, "EKF5s4m", heading=True, timing=False)["pose"][-1]
    assert _dist(ek, EKF1) <= EKF1[2]
    rates = rb.fuse(bag1, "KF2s3m", heading=False, timing=False)["pose"][-1]
    assert _dist(rates, EKF1) > 10.0        # 84 m: their endpoint rides on the IMU orientation heading


@needs2
def test_test2_endpoint_vs_robot_localization(bag2):
    assert bag2.imu_frame == "base_link" and np.allclose(bag2.R_base_imu, np.eye(3))
    assert len(bag2.gps_t) == 0
    hd = rb.fuse(bag2, "KF2s3m", heading=True, timing=False)["pose"][-1]
    assert _dist(hd, EKF2) <= EKF2[2]
    # the planar model needs the horizontal speed: without the pitch projection 0.20 m (> tolerance)
    flat = rb.fuse(bag2, "KF2s3m", heading=True, project_pitch=False, timing=False)["pose"][-1]
    assert _dist(flat, EKF2) > _dist(hd, EKF2)
    rates = rb.fuse(bag2, "KF2s3m", heading=False, timing=False)["pose"][-1]
    assert _dist(rates, EKF2) < 1.0         # 0.75 m, see the module docstring


@needs1
def test_test1_event_gps_fewer_fixes(bag1):
    rows, info = rb.gps_experiment(bag1, "KF2s3m", ra_lims=(10, 20), timing=False)
    by = {(r["method"].split()[0], r["ra_lim"]): r for r in rows}
    only = by[("odometry+IMU", None)]
    orient = next(r for r in rows if "orientation" in r["method"])
    tb = by[("time-based", None)]
    e10, e20 = by[("event-based", 10.0)], by[("event-based", 20.0)]
    assert 120 < math.degrees(info["phi"]) < 130 and info["n_eval"] > 400
    # the GPS sides with the gyro heading, not the IMU orientation that robot_localization fuses
    assert only["rmse"] < 0.5 * orient["rmse"]
    assert tb["fixes"] == info["n_correction"] and tb["rmse"] < 0.3 * only["rmse"]
    assert 0.95 < tb["nis"] / 2.0 < 1.25 + 0.01     # Q_p consistent on the correction fixes (2.14)
    # accuracy per message: far fewer fixes, RMSE within a factor of the time-based one
    assert e10["fixes"] < 0.25 * tb["fixes"] and e10["rmse"] < 1.6 * tb["rmse"]
    assert e20["fixes"] < 0.10 * tb["fixes"] and e20["rmse"] < 2.0 * tb["rmse"]
    assert e20["rmse"] < 0.3 * only["rmse"]
    # the evaluation fixes are never fused
    assert np.all(tb["used_idx"] % 2 == 0)


# ----------------------------------------------------------------------------- issue 10: damaged input

needs_rosbags = pytest.mark.skipif(not _HAVE, reason="rosbags not installed")


def write_synthetic_bag(path, n_imu=300, nan_imu_cov_at=None, nan_odom_at=None, gyro_at=None):
    """A ROS 1 bag: IMU at 50 Hz in base_link (yaw rate 0.1 rad/s), odometry at 25 Hz (v = 0.5 m/s,
    w = 0.1 rad/s), so the endpoint is the arc of radius 5 m."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Odometry, Imu = T["nav_msgs/msg/Odometry"], T["sensor_msgs/msg/Imu"]
    H, Time, V, Q = (T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"], T["geometry_msgs/msg/Vector3"],
                     T["geometry_msgs/msg/Quaternion"])
    with Writer(path) as w:
        co = w.add_connection("/odom", Odometry.__msgtype__, typestore=ts)
        ci = w.add_connection("/imu/data", Imu.__msgtype__, typestore=ts)
        for k in range(n_imu):
            t = 1.0 + 0.02 * k
            st = Time(sec=int(t), nanosec=int(round((t % 1) * 1e9)))
            yaw = 0.1 * t
            q = Q(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            cw = np.zeros(9)
            cw[8] = np.nan if k == nan_imu_cov_at else 4e-4
            cyaw = np.zeros(9)
            cyaw[8] = 1e-3
            m = Imu(header=H(seq=k, stamp=st, frame_id="base_link"), orientation=q, orientation_covariance=cyaw,
                    angular_velocity=V(x=0.0, y=0.0, z=1e30 if k == gyro_at else 0.1),
                    angular_velocity_covariance=cw, linear_acceleration=V(x=0.0, y=0.0, z=9.81),
                    linear_acceleration_covariance=np.zeros(9))
            w.write(ci, int(t * 1e9), ts.serialize_ros1(m, Imu.__msgtype__))
            if k % 2 == 0:
                cov = np.zeros(36)
                cov[0], cov[35] = 1e-3, 0.03
                pose = T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                                     orientation=q), covariance=np.zeros(36))
                v = np.nan if k == nan_odom_at else 0.5
                twist = T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=V(x=v, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.1)),
                    covariance=cov)
                o = Odometry(header=H(seq=k, stamp=st, frame_id="odom"), child_frame_id="base_link",
                             pose=pose, twist=twist)
                w.write(co, int(t * 1e9), ts.serialize_ros1(o, Odometry.__msgtype__))
    return path


def _arc_end(v=0.5, w=0.1, theta0=0.1, T=5.98):
    r = v / w
    return np.array([r * (math.sin(theta0 + w * T) - math.sin(theta0)), r * (math.cos(theta0) - math.cos(theta0 + w * T))])


@needs_rosbags
def test_synthetic_bag_endpoint_is_the_arc(tmp_path):
    d = rb.load_odom_imu_gps(write_synthetic_bag(tmp_path / "ok.bag"))
    assert len(d.imu_t) == 300 and sum(d.dropped.values()) == 0
    end = rb.fuse(d, "KF2s3m", timing=False)["pose"][-1]
    assert np.linalg.norm(end[:2] - _arc_end()) < 0.05          # 0.011 m: the first held odometry step


@needs_rosbags
@pytest.mark.parametrize("kw, reason", [(dict(nan_imu_cov_at=100), "imu_non_finite"),
                                        (dict(nan_odom_at=50), "odom_non_finite"),
                                        (dict(gyro_at=70), "imu_implausible")])
def test_one_bad_sample_is_dropped_and_counted_not_spread(tmp_path, kw, reason):
    # before: one NaN in one IMU covariance made R_v NaN (np.median), and 3060 of 3061 poses NaN on test2
    d = rb.load_odom_imu_gps(write_synthetic_bag(tmp_path / "bad.bag", **kw))
    assert d.dropped[reason] == 1 and sum(d.dropped.values()) == 1
    pose = rb.fuse(d, "KF2s3m", timing=False)["pose"]
    assert np.all(np.isfinite(pose))
    assert np.linalg.norm(pose[-1, :2] - _arc_end()) < 0.05


@needs_rosbags
def test_damaged_bags_raise_bag_error_naming_the_file(tmp_path):
    good = write_synthetic_bag(tmp_path / "src.bag", n_imu=40).read_bytes()
    rng = np.random.default_rng(7)
    cases = [b"", b"#ROSBAG V2.0\n", b"garbage" * 100, good[: len(good) // 2], good[:4000], good[:-7]]
    for _ in range(40):
        b = bytearray(good)
        for i in rng.integers(0, len(b), 3):
            b[i] = rng.integers(0, 256)
        cases.append(bytes(b))
    errors = 0
    for k, data in enumerate(cases):
        f = tmp_path / f"damaged{k}.bag"
        f.write_bytes(data)
        try:
            d = rb.load_odom_imu_gps(f)
        except rb.BagError as e:                 # was OSError, AssertionError, KeyError, ...
            assert f"damaged{k}.bag" in str(e)
            errors += 1
            continue
        for a in (d.odom_v, d.odom_w, d.imu_w, d.imu_var_w, d.imu_yaw):
            assert np.all(np.isfinite(a))
        assert np.all(np.abs(d.imu_w) <= rb.MAX_RATE) and np.all(np.abs(d.odom_v) <= rb.MAX_SPEED)
    assert errors >= 6
    with pytest.raises(rb.BagError):
        rb.load_odom_imu_gps(tmp_path)           # a directory is not a bag
    assert issubclass(rb.BagError, ValueError)
