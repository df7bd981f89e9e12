"""ROS bag loader for odometry + IMU (+ GPS) replays, e.g. robot_localization's regression bags.

:func:`load_odom_imu_gps` reads a ROS 1 or ROS 2 bag with ``rosbags.highlevel.AnyReader`` (the
pure-Python ``rosbags`` package, an optional dependency imported only when called) and returns numpy
arrays: wheel odometry (forward speed ``v`` and yaw rate ``w`` from ``nav_msgs/Odometry`` twist, with
their variances), IMU (yaw rate about the *base* z axis with its variance, the base heading derived
from the IMU orientation, pitch/roll, raw gyro and accelerometer) and GPS fixes (``sensor_msgs/NavSatFix``
latitude, longitude, altitude, status, 3x3 position covariance).  Times are the header stamps in
seconds.  Nothing is copied from the bag; the loader takes a path (:func:`find_bag` locates the
robot_localization bags in ``$EVLOC_DATA`` or a ``shared/data`` folder, as the MRCLAM loader does).

IMU mounting (which IMU axis carries the body yaw rate).  The IMU of robot_localization's test1.bag
(frame ``imu_link``) is mounted rotated: its launch file publishes base_link -> imu_link with
yaw = -pi/2, roll = +pi/2, i.e. ``R_base_imu = [[0,0,-1],[-1,0,0],[0,1,0]]``, so base z = IMU +y.
Without that transform the loader finds the mounting from the data (:func:`estimate_base_from_imu`):

* **up axis from gravity**: an accelerometer at rest or at constant velocity reads +g along the
  up axis, so the signed IMU axis with the largest mean ``|linear_acceleration|`` is base +z
  (test1: IMU +y, mean 9.79 m/s^2; test2: IMU +z, 9.75 m/s^2).  We use gravity rather than the
  gyro/odometry match because it needs no wheel odometry - the Jackal's odometry yaw rate in test2
  is poor (it integrates to 35.7 rad against the gyro's 4.8 rad; correlation 0.53) - and because it
  is a property of the mounting alone.  The gyro-vs-odometry match is computed as a check and
  stored: on test1 IMU +y is also the best match (RMS 0.050 rad/s, correlation 0.86; -y gives
  0.175), on test2 IMU +z (0.79 vs >= 0.91 for the others).
* **forward axis**: of the two remaining axes, the one whose acceleration correlates best (with sign)
  with the derivative of the odometry speed.  Only needed for the heading from the orientation
  (the yaw rate needs the up axis only).  On test1 this gives IMU -z, matching the launch file.

Pass ``R_base_imu`` to use a known transform instead (a frame_id equal to ``base_frame`` means identity).

Heading from the orientation: ``R_world_base = R_world_imu R_base_imu^T``; yaw = atan2(R[1,0], R[0,0])
(unwrapped), pitch = asin(-R[2,0]), roll = atan2(R[2,1], R[2,2]).  Its variance is the base-z entry of
``R_base_imu Sigma R_base_imu^T`` (the message's orientation covariance, taken as small-angle).
The orientation of a magnetometer-aided IMU is an absolute heading (a compass); see
``benchmarks/robot_localization_bags.py`` for what that does on test1.

What the data say about heading on test1 (Husky, "slightly broken Microstrain 3DM-GX2" per its launch
file): the orientation heading drifts against the gyro, d(yaw)/dt = 0.990 w_gyr + 0.92 mrad/s (0.36
rad over the 395 s), and the GPS sides with the gyro (a rigid 2-D fit of the dead-reckoned track to
the fixes leaves 3.1 m RMS with the gyro heading, 21 m with the orientation heading).
robot_localization's test configuration fuses the orientation as an absolute heading, so its endpoint
(x=-40.05, y=-77.00) follows the orientation; rates-only fusion ends 84 m away from it.  Both forms are
offered (:func:`fuse` ``heading=``).  On test2 (Jackal, IMU in base_link) orientation and gyro agree
to 0.03 rad, but the odometry yaw rate is wrong by a factor ~2 (see :func:`estimate_base_from_imu`).
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from evloc_drake.validation import DataError

__all__ = ["BagData", "BagError", "load_odom_imu_gps", "find_bag", "estimate_base_from_imu", "quat_to_matrix",
           "lla_to_enu", "rosbags_available"]

#: robot_localization's test1 launch file: static_transform_publisher 0 -0.3 0.52 -1.5708 0 1.5708 base_link imu_link
TEST1_R_BASE_IMU = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

_AXES = ("x", "y", "z")


#: plausibility bounds of a sample (beyond them it is dropped and counted as ``*_implausible``): rates of
#: a MEMS gyro's widest range (2000 deg/s), accelerations of 16 g, ground-robot speeds, variances up to
#: 1e6 (ROS marks "unknown" with -1), stamps within a day of the topic's median stamp
MAX_RATE = 35.0           # rad/s
MAX_ACCEL = 160.0         # m/s^2
MAX_SPEED = 50.0          # m/s
MAX_VARIANCE = 1e6
MAX_STAMP_SPREAD = 86400.0   # s
MAX_POSITION = 1e7        # m, odometry pose


class BagError(DataError):
    """A bag that cannot be used: damaged (unreadable, truncated, bad records), or without the topics or
    messages asked for.  The message names the file."""


def rosbags_available() -> bool:
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError:
        return False
    return True


def find_bag(name: str, sub: str = "robot_localization") -> Optional[Path]:
    """``$EVLOC_DATA/sub/name`` if set, else the first ``shared/data/sub/name`` found walking up from
    the cwd and from this file.  None when absent."""
    env = os.environ.get("EVLOC_DATA")
    if env:
        p = Path(env) / sub / name
        return p if p.is_file() else None
    for start in (Path.cwd(), Path(__file__).resolve()):
        for d in [start, *start.parents]:
            p = d / "shared" / "data" / sub / name
            if p.is_file():
                return p
    return None


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrices (n, 3, 3) from quaternions (n, 4) ordered x, y, z, w (normalised here)."""
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def lla_to_enu(lat, lon, alt, lat0: float, lon0: float, alt0: float):
    """WGS-84 geodetic (deg, deg, m) -> local East-North-Up (m) at (lat0, lon0, alt0), via ECEF."""
    a, f = 6378137.0, 1.0 / 298.257223563
    e2 = f * (2.0 - f)

    def ecef(la, lo, h):
        la, lo = np.radians(la), np.radians(lo)
        N = a / np.sqrt(1.0 - e2 * np.sin(la) ** 2)
        return np.stack([(N + h) * np.cos(la) * np.cos(lo), (N + h) * np.cos(la) * np.sin(lo),
                         (N * (1.0 - e2) + h) * np.sin(la)], axis=-1)

    d = ecef(np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float)) - ecef(lat0, lon0, alt0)
    la0, lo0 = math.radians(lat0), math.radians(lon0)
    sl, cl, so, co = math.sin(la0), math.cos(la0), math.sin(lo0), math.cos(lo0)
    T = np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])
    return d @ T.T


@dataclass
class BagData:
    """Arrays from one bag (times in s, header stamps).  ``odom_*`` (n_o,), ``imu_*`` (n_i,),
    ``gps_*`` (n_g,) (empty when the bag has no fixes)."""

    path: Path
    odom_t: np.ndarray
    odom_v: np.ndarray          # twist.linear.x [m/s]
    odom_w: np.ndarray          # twist.angular.z [rad/s]
    odom_var_v: np.ndarray      # twist covariance [0]
    odom_var_w: np.ndarray      # twist covariance [35]
    odom_pose: np.ndarray       # (n_o, 3) x, y, yaw of the odometry message's own pose
    imu_t: np.ndarray
    imu_w: np.ndarray           # yaw rate about base z [rad/s]
    imu_var_w: np.ndarray
    imu_yaw: np.ndarray         # base heading from the orientation, unwrapped [rad]
    imu_var_yaw: np.ndarray
    imu_pitch: np.ndarray
    imu_roll: np.ndarray
    imu_gyro: np.ndarray        # (n_i, 3) raw angular_velocity, IMU frame
    imu_accel: np.ndarray       # (n_i, 3) raw linear_acceleration, IMU frame
    gps_t: np.ndarray
    gps_lat: np.ndarray
    gps_lon: np.ndarray
    gps_alt: np.ndarray
    gps_status: np.ndarray      # NavSatStatus.status (-1 no fix, 0 fix, 1 SBAS, 2 GBAS)
    gps_cov: np.ndarray         # (n_g, 3, 3) position covariance (ENU, m^2)
    gps_cov_type: np.ndarray
    R_base_imu: np.ndarray
    imu_frame: str = ""
    topics: Dict[str, str] = field(default_factory=dict)
    mounting: Dict[str, object] = field(default_factory=dict)
    #: samples dropped by the loader, by reason (``odom_non_finite``, ``imu_non_finite``,
    #: ``imu_duplicate_stamp``, ``gps_non_finite``): a NaN anywhere in a sample's fields used here
    dropped: Dict[str, int] = field(default_factory=dict)

    @property
    def t0(self) -> float:
        return float(min(self.odom_t[0], self.imu_t[0]))

    @property
    def duration(self) -> float:
        return float(max(self.odom_t[-1], self.imu_t[-1]) - self.t0)


def _signed_axis(vec):
    k = int(np.argmax(np.abs(vec)))
    s = 1.0 if vec[k] >= 0 else -1.0
    e = np.zeros(3)
    e[k] = s
    return e, ("+" if s > 0 else "-") + _AXES[k]


def estimate_base_from_imu(gyro, accel, imu_t, odom_t, odom_v, odom_w):
    """``(R_base_imu, info)`` from the data: base z = the IMU axis gravity points along (largest
    mean |accel|, with its sign); base x = of the two others, the signed axis whose acceleration
    best correlates with d(v_odom)/dt; base y = z x x.  ``info`` gives the chosen axes and, for each
    signed axis, the RMS difference between the gyro and the odometry yaw rate (the cross-check)."""
    gyro = np.asarray(gyro, float)
    accel = np.asarray(accel, float)
    e_up, up_name = _signed_axis(accel.mean(axis=0))
    k_up = int(np.argmax(np.abs(e_up)))
    w_o = np.interp(imu_t, odom_t, odom_w)
    rms = {}
    for k in range(3):
        for s in (1.0, -1.0):
            rms[("+" if s > 0 else "-") + _AXES[k]] = float(np.sqrt(np.mean((s * gyro[:, k] - w_o) ** 2)))
    # forward axis: correlation of the horizontal accelerations with the odometry acceleration
    dt = float(np.median(np.diff(imu_t)))
    n = max(1, int(round(0.5 / dt)))                      # 0.5 s moving average (both signals)
    kern = np.ones(n) / n
    v_i = np.interp(imu_t, odom_t, odom_v)
    dv = np.convolve(np.gradient(v_i, imu_t), kern, "same")
    corr = {}
    for k in range(3):
        if k == k_up:
            continue
        a = np.convolve(accel[:, k] - accel[:, k].mean(), kern, "same")
        c = float(np.corrcoef(a, dv)[0, 1]) if np.std(a) > 0 and np.std(dv) > 0 else 0.0
        corr[_AXES[k]] = c
    kf = max(corr, key=lambda a: abs(corr[a]))
    e_f = np.zeros(3)
    e_f[_AXES.index(kf)] = 1.0 if corr[kf] >= 0 else -1.0
    fwd_name = ("+" if corr[kf] >= 0 else "-") + kf
    R = np.vstack([e_f, np.cross(e_up, e_f), e_up])
    best_rate = min(rms, key=rms.get)
    info = {"up_axis": up_name, "forward_axis": fwd_name, "gyro_odom_rms": rms,
            "best_rate_axis": best_rate, "forward_corr": corr, "source": "data"}
    return R, info


def load_odom_imu_gps(path, odom_topic: Optional[str] = None, imu_topic: str = "/imu/data",
                      gps_topic: str = "/fix", R_base_imu=None, base_frame: str = "base_link",
                      start: Optional[float] = None, stop: Optional[float] = None) -> BagData:
    """Read odometry, IMU and GPS from a bag into numpy arrays (see :class:`BagData`).

    ``odom_topic=None`` takes the first ``nav_msgs/Odometry`` connection.  ``R_base_imu`` (3x3,
    maps IMU-frame vectors to the base frame); ``None``: identity when the IMU's frame_id is
    ``base_frame``, else estimated from the data (:func:`estimate_base_from_imu`, module docstring).
    ``start``/``stop`` (s, bag time relative to its first message) keep a window.
    Samples with a non-finite field (stamp, twist and its variances, pose; IMU rates, accelerations,
    orientation (or a zero quaternion) and the variances used; GPS position and covariance) are dropped
    and counted in ``BagData.dropped``, as are IMU samples repeating the previous stamp.
    Raises ImportError (with the install hint) when ``rosbags`` is missing, FileNotFoundError for
    a missing path, :class:`BagError` (naming the file) for a damaged bag or one without an odometry
    or IMU topic or messages."""
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as e:  # pragma: no cover - exercised only without rosbags
        raise ImportError("load_odom_imu_gps needs the 'rosbags' package: pip install 'rosbags>=0.10'") from e
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(p)
    try:
        od, im, gp, imu_frame, topics = _read_bag(AnyReader, p, odom_topic, imu_topic, gps_topic, start, stop)
    except BagError:
        raise
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as e:          # rosbags raises many types on damaged input (OSError, AssertionError, ...)
        raise BagError(f"{p}: damaged or unreadable bag ({type(e).__name__}: {' '.join(str(e).split())[:200]})") from e
    dropped = {}
    O = _finite_rows(np.array(od, dtype=float).reshape(-1, 8), dropped, "odom_non_finite")
    O = _plausible_rows(O, (np.abs(O[:, 1]) <= MAX_SPEED) & (np.abs(O[:, 2]) <= MAX_RATE)
                        & _variance_ok(O[:, 3:5]) & np.all(np.abs(O[:, 5:7]) <= MAX_POSITION, axis=1),
                        dropped, "odom_implausible")
    I = np.array(im, dtype=float).reshape(-1, 29)
    qn = np.linalg.norm(I[:, 7:11], axis=1)
    keep = np.all(np.isfinite(I[:, :11]), axis=1) & (qn > 1e-6)
    dropped["imu_non_finite"] = int((~keep).sum())
    I = I[keep]
    I = _plausible_rows(I, np.all(np.abs(I[:, 1:4]) <= MAX_RATE, axis=1)
                        & np.all(np.abs(I[:, 4:7]) <= MAX_ACCEL, axis=1), dropped, "imu_implausible")
    if len(O) < 1 or len(I) < 2:
        raise BagError(f"{p}: no usable odometry or IMU messages in the window "
                       f"({len(O)} odometry, {len(I)} IMU after dropping {dropped})")
    O = O[np.argsort(O[:, 0], kind="stable")]
    I = I[np.argsort(I[:, 0], kind="stable")]
    dup = np.r_[False, np.diff(I[:, 0]) <= 0]
    dropped["imu_duplicate_stamp"] = int(dup.sum())
    I = I[~dup]
    gyro, accel = I[:, 1:4], I[:, 4:7]
    if R_base_imu is not None:
        R = np.asarray(R_base_imu, float)
        mounting = {"source": "given"}
    elif imu_frame.lstrip("/") == base_frame:
        R = np.eye(3)
        mounting = {"source": f"frame_id {imu_frame!r} is the base frame"}
    else:
        R, mounting = estimate_base_from_imu(gyro, accel, I[:, 0], O[:, 0], O[:, 1], O[:, 2])
    Sw = I[:, 11:20].reshape(-1, 3, 3)
    So = I[:, 20:29].reshape(-1, 3, 3)
    var_w = np.einsum("j,njk,k->n", R[2], Sw, R[2])
    var_yaw = np.einsum("j,njk,k->n", R[2], So, R[2])
    ok = np.isfinite(var_w) & np.isfinite(var_yaw)
    dropped["imu_non_finite"] += int((~ok).sum())
    bad = ok & ~(_variance_ok(var_w[:, None]) & _variance_ok(var_yaw[:, None]))
    dropped["imu_implausible"] += int(bad.sum())
    ok &= ~bad
    I, var_w, var_yaw = I[ok], var_w[ok], var_yaw[ok]
    if len(I) < 2:
        raise BagError(f"{p}: fewer than 2 usable IMU messages (dropped {dropped})")
    gyro, accel, quat = I[:, 1:4], I[:, 4:7], I[:, 7:11]
    w_base = gyro @ R.T
    Rwb = quat_to_matrix(quat) @ R.T
    yaw = np.unwrap(np.arctan2(Rwb[:, 1, 0], Rwb[:, 0, 0]))
    pitch = np.arcsin(np.clip(-Rwb[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(Rwb[:, 2, 1], Rwb[:, 2, 2])
    G = np.array(gp, dtype=float).reshape(-1, 15)
    G = np.delete(G, np.flatnonzero(~np.all(np.isfinite(G[:, [0, 1, 2, 3, *range(6, 15)]]), axis=1)), axis=0) \
        if len(G) else G
    dropped["gps_non_finite"] = len(gp) - len(G)
    G = _plausible_rows(G, (np.abs(G[:, 1]) <= 90.0) & (np.abs(G[:, 2]) <= 180.0) & (np.abs(G[:, 3]) <= 1e5)
                        & np.all((G[:, 6:15] >= -MAX_VARIANCE) & (G[:, 6:15] <= MAX_VARIANCE), axis=1),
                        dropped, "gps_implausible")
    G = G[np.argsort(G[:, 0], kind="stable")]
    return BagData(
        path=p, odom_t=O[:, 0], odom_v=O[:, 1], odom_w=O[:, 2], odom_var_v=O[:, 3], odom_var_w=O[:, 4],
        odom_pose=O[:, 5:8], imu_t=I[:, 0], imu_w=w_base[:, 2], imu_var_w=var_w, imu_yaw=yaw,
        imu_var_yaw=var_yaw, imu_pitch=pitch, imu_roll=roll, imu_gyro=gyro, imu_accel=accel,
        gps_t=G[:, 0], gps_lat=G[:, 1], gps_lon=G[:, 2], gps_alt=G[:, 3], gps_status=G[:, 4].astype(int),
        gps_cov=G[:, 6:15].reshape(-1, 3, 3), gps_cov_type=G[:, 5].astype(int), R_base_imu=R,
        imu_frame=imu_frame, topics=topics, mounting=mounting, dropped=dropped)


def _variance_ok(V):
    """Rows of variances each -1 ("unknown" in ROS) or in [0, MAX_VARIANCE]."""
    return np.all((V == -1.0) | ((V >= 0.0) & (V <= MAX_VARIANCE)), axis=1)


def _plausible_rows(A, ok, dropped, reason):
    """Rows of ``A`` with ``ok`` and a stamp (column 0) within MAX_STAMP_SPREAD of the median stamp."""
    if len(A):
        ok = ok & (np.abs(A[:, 0] - np.median(A[:, 0])) <= MAX_STAMP_SPREAD)
    dropped[reason] = int((~ok).sum())
    return A[ok]


def _finite_rows(A, dropped, reason):
    keep = np.all(np.isfinite(A), axis=1)
    dropped[reason] = int((~keep).sum())
    return A[keep]


def _read_bag(AnyReader, p, odom_topic, imu_topic, gps_topic, start, stop):
    """Raw rows of the odometry, IMU and GPS messages (see :func:`load_odom_imu_gps`)."""
    od, im, gp = [], [], []
    imu_frame = ""
    with AnyReader([p]) as reader:
        conns = list(reader.connections)
        if odom_topic is None:
            odom_topic = next((c.topic for c in conns if c.msgtype.endswith("Odometry")), None)
        wanted = {odom_topic, imu_topic, gps_topic}
        sel = [c for c in conns if c.topic in wanted]
        topics = {c.topic: c.msgtype for c in sel}
        if odom_topic not in topics or imu_topic not in topics:
            raise BagError(f"{p}: need an odometry and an IMU topic; found {[(c.topic, c.msgtype) for c in conns]}")
        t_first = reader.start_time * 1e-9
        lo = -math.inf if start is None else t_first + start
        hi = math.inf if stop is None else t_first + stop
        for c, t_rec, raw in reader.messages(connections=sel):
            if not lo <= t_rec * 1e-9 <= hi:
                continue
            m = reader.deserialize(raw, c.msgtype)
            st = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
            if c.topic == odom_topic:
                tw = m.twist.twist
                cv = m.twist.covariance
                q = m.pose.pose.orientation
                yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
                od.append((st, tw.linear.x, tw.angular.z, cv[0], cv[35],
                           m.pose.pose.position.x, m.pose.pose.position.y, yaw))
            elif c.topic == imu_topic:
                imu_frame = m.header.frame_id
                a, l, q = m.angular_velocity, m.linear_acceleration, m.orientation
                im.append((st, a.x, a.y, a.z, l.x, l.y, l.z, q.x, q.y, q.z, q.w,
                           *np.asarray(m.angular_velocity_covariance, float),
                           *np.asarray(m.orientation_covariance, float)))
            else:
                gp.append((st, m.latitude, m.longitude, m.altitude, m.status.status,
                           m.position_covariance_type, *np.asarray(m.position_covariance, float)))
    return od, im, gp, imu_frame, topics


# ============================================================================ replay into our kernels
#
# The bag is replayed on the IMU's own grid: one kernel step per IMU message (Ts = the median IMU
# period, 33.3 ms on test1 and 20 ms on test2; the stamps are regular to < 1 %), with the latest
# odometry message (stamp <= the IMU stamp) held, as in the thesis's ZOH sensors.  Holding the 10 Hz
# Husky odometry at 30 Hz reuses each message ~3 times (R_v is then effectively R_v / 3 for those
# rows; left as is, the Husky's odometry speed noise is not the limiting error here).  The input u of
# (3.23) is zero (random-walk velocities, no accelerometer input).


#: Husky footprint (0.99 m x 0.67 m), for the area event (6.7).
HUSKY_AREA = 0.99 * 0.67
#: "no information" variance for rows of z_p a sensor does not measure (GPS heading, IMU x/y).
BIG = 1e6


def imu_grid(data: BagData, rows: str = "3m", project_pitch: bool = True):
    """``(t, Z, R_v, Ts)``: the IMU-rate measurement grid.

    ``rows='3m'``: z_v = [v_odom, w_odom, w_gyr]; ``'2m'``: z_v = [v_odom, w_gyr] (no odometry yaw
    rate); ``'4m'``: z_v = [v_odom, w_odom, w_gyr, w_comp] with
    w_comp the time difference of the IMU-orientation heading (the thesis's compass rate), variance
    ``2 var_yaw / dt^2``.  ``project_pitch``: v_odom * cos(pitch) (the planar models need the
    horizontal speed; the Jackal of test2 climbs 0.74 m).  R_v is the diagonal of the message
    covariances (medians).  Row 0 (the first IMU sample) carries NaN (no step is taken there)."""
    t = data.imu_t
    Ts = float(np.median(np.diff(t)))
    j = np.searchsorted(data.odom_t, t, side="right") - 1
    ok = j >= 0
    jj = np.clip(j, 0, None)
    v = np.where(ok, data.odom_v[jj], np.nan)
    if project_pitch:
        v = v * np.cos(data.imu_pitch)
    wo = np.where(ok, data.odom_w[jj], np.nan)
    cols = [v, wo, data.imu_w]
    R = [np.nanmedian(data.odom_var_v), np.nanmedian(data.odom_var_w), np.nanmedian(data.imu_var_w)]
    if rows == "4m":
        wc = np.r_[np.nan, np.diff(data.imu_yaw) / np.diff(t)]
        cols.append(wc)
        R.append(2.0 * float(np.nanmedian(data.imu_var_yaw)) / Ts ** 2)
    elif rows == "2m":
        cols, R = [cols[0], cols[2]], [R[0], R[2]]
    elif rows != "3m":
        raise ValueError("rows must be '2m', '3m' or '4m'")
    Z = np.column_stack(cols)
    Z[0] = np.nan
    return t, Z, np.asarray(R, float), Ts


def replay(kernel, t, Z, x0, P0=None, heading=None, gps=None, trigger="none", ra_lim=None,
           robot_area: float = HUSKY_AREA, timing: bool = True):
    """Run ``kernel`` over the grid ``(t, Z)`` from ``x0`` (numpy, no Drake).

    ``heading``: ``(yaw, var_yaw)`` arrays on the grid -> a heading-only global correction at every
    step (z_p = [x, y, yaw], R_p = diag(BIG, BIG, var_yaw)), i.e. the IMU orientation fused as an
    absolute heading, as robot_localization's test configuration does.
    ``gps``: ``(t_fix, xy (n,2), cov (n,2,2))`` fixes already in the estimator's frame, offered at the
    first step whose time is >= the fix stamp; position-only correction (heading row BIG).
    ``trigger``: ``'none'`` (fixes ignored), ``'time'`` (every offered fix is fused) or ``'event'``
    (fused only when R_A = area_ratio(P_xy, robot_area) > ra_lim, (6.7)).
    Returns a dict: ``t``, ``pose`` (n, 3), ``P_xy`` (n, 2, 2), ``gps_used`` (indices of fused fixes),
    ``nis`` (normalised innovation squared of each fused fix, 2 dof),
    ``ra`` (R_A per step), ``us_per_step`` (kernel calls only, local + global, per grid step)."""
    from evloc_drake.estimation.events import area_ratio

    n = len(t)
    x, P = kernel.initial_state(x0, P0)
    pose = np.empty((n, 3))
    Pxy = np.empty((n, 2, 2))
    ra = np.empty(n)
    pose[0] = x[:3]
    Pxy[0] = P[:2, :2]
    ra[0] = area_ratio(P[:2, :2], robot_area)
    u = np.zeros(kernel.u_dim)
    used, nis = [], []
    if gps is not None:
        gt, gxy, gcov = gps
        gk = np.searchsorted(t, gt, side="left")      # step index at which each fix is offered
        order = np.argsort(gk, kind="stable")
        gk, gorder = gk[order], order
        gi = 0
    Rh = np.diag([BIG, BIG, 1.0])
    Rg = np.diag([1.0, 1.0, BIG])
    clock = time.perf_counter
    spent = 0.0
    for k in range(1, n):
        z = Z[k]
        c0 = clock() if timing else 0.0
        x, P = kernel.local_step(x, P, u, z)
        if heading is not None:
            Rh[2, 2] = heading[1][k]
            x, P = kernel.global_correct(x, P, (x[0], x[1], heading[0][k]), Rh)
        if timing:
            spent += clock() - c0
        if gps is not None:
            while gi < len(gk) and gk[gi] <= k:
                i = gorder[gi]
                gi += 1
                if trigger == "none":
                    continue
                if trigger == "event" and not area_ratio(P[:2, :2], robot_area) > ra_lim:
                    continue
                Rg[:2, :2] = gcov[i]
                nu = gxy[i] - x[:2]
                nis.append(float(nu @ np.linalg.solve(P[:2, :2] + gcov[i], nu)))
                c0 = clock() if timing else 0.0
                x, P = kernel.global_correct(x, P, (gxy[i, 0], gxy[i, 1], x[2]), Rg)
                if timing:
                    spent += clock() - c0
                used.append(int(i))
        pose[k] = x[:3]
        Pxy[k] = P[:2, :2]
        ra[k] = area_ratio(P[:2, :2], robot_area)
    return {"t": t, "pose": pose, "P_xy": Pxy, "ra": ra, "gps_used": np.array(used, int),
            "nis": np.array(nis),
            "us_per_step": 1e6 * spent / max(n - 1, 1)}


def odometry_dead_reckoning(data: BagData, theta0: float = 0.0, project_pitch: bool = True):
    """Wheel odometry alone ((3.11) with the message's v, w held between its stamps): (t, pose (n, 3))."""
    t = data.odom_t
    v = data.odom_v * (np.cos(np.interp(t, data.imu_t, data.imu_pitch)) if project_pitch else 1.0)
    w = data.odom_w
    dt = np.diff(t)
    th = np.r_[theta0, theta0 + np.cumsum(w[:-1] * dt)]
    mid = th[:-1] + 0.5 * dt * w[:-1]
    x = np.r_[0.0, np.cumsum(v[:-1] * dt * np.cos(mid))]
    y = np.r_[0.0, np.cumsum(v[:-1] * dt * np.sin(mid))]
    return t, np.column_stack([x, y, th])


def fit_rigid_2d(src, dst):
    """Least-squares rotation angle phi and translation c with dst ~ R(phi) src + c (2-D Procrustes)."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    ms, md = src.mean(0), dst.mean(0)
    A, B = src - ms, dst - md
    phi = math.atan2(float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])), float(np.sum(A * B)))
    c, s = math.cos(phi), math.sin(phi)
    Rm = np.array([[c, -s], [s, c]])
    return phi, md - Rm @ ms


def gps_in_odom_frame(data: BagData, est_t, est_xy, window: float = 30.0, v_moving: float = 0.05):
    """Fixes as positions in the estimator's (odometry) frame.

    1. WGS-84 -> local ENU at the first fix (:func:`lla_to_enu`).
    2. Heading offset (and translation) between ENU and the odometry frame: a 2-D rigid fit
       (:func:`fit_rigid_2d`) of the fixes in the first ``window`` seconds of motion (from the first
       odometry speed above ``v_moving``) to the estimate ``est_xy`` interpolated at the fix stamps.
       The estimate should be the odometry + IMU one (no GPS); its own error over those seconds
       enters the alignment, and the fixes used here are not used for evaluation.
    Returns ``(xy (n, 2), cov (n, 2, 2), info)`` with ``info = {phi, c, t_align_end, n_align}``."""
    enu = lla_to_enu(data.gps_lat, data.gps_lon, data.gps_alt, data.gps_lat[0], data.gps_lon[0], data.gps_alt[0])
    moving = np.flatnonzero(np.abs(data.odom_v) > v_moving)
    t_start = float(data.odom_t[moving[0]]) if moving.size else float(data.odom_t[0])
    t_end = t_start + window
    m = (data.gps_t <= t_end) & (data.gps_t >= est_t[0])
    ex = np.interp(data.gps_t[m], est_t, est_xy[:, 0])
    ey = np.interp(data.gps_t[m], est_t, est_xy[:, 1])
    phi, c = fit_rigid_2d(np.column_stack([ex, ey]), enu[m, :2])   # enu ~ R(phi) est + c
    cs, sn = math.cos(phi), math.sin(phi)
    Rm = np.array([[cs, -sn], [sn, cs]])
    xy = (enu[:, :2] - c) @ Rm                                      # R^T (enu - c)
    cov = np.einsum("ij,njk,kl->nil", Rm.T, data.gps_cov[:, :2, :2], Rm)
    return xy, cov, {"phi": phi, "c": c, "t_align_end": t_end, "n_align": int(m.sum())}


# ============================================================================ configured runs

#: Process noise as spectral densities (Q_k = q Ts): pose x, y [m^2/s], heading [rad^2/s], v [(m/s)^2/s],
#: w [(rad/s)^2/s].  Priors, not fitted to the endpoints: the velocity terms are large so that (v, w)
#: follow the sensors (u = 0); q_xy = 0.01 and q_theta = 1e-5 give a mean GPS innovation NIS of 2.1
#: (2 expected) on the *correction* fixes of test1 in the time-based run (0.003 -> 3.2, 0.03 -> 1.3,
#: 0.1 -> 0.66), so they were kept; the evaluation fixes were not used to pick them.
Q_SPECTRAL = (0.01, 0.01, 1e-5, 1.0, 1.0)
#: Initial covariance: pose as robot_localization's tests (1e-9), velocities 1e-3.
P0_DEFAULT = (1e-9, 1e-9, 1e-9, 1e-3, 1e-3)
#: H_v of the 3-measurement local KF, z_v = [v_odom, w_odom, w_gyr].
H_V_3M = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
#: H_v of the 2-measurement local KF, z_v = [v_odom, w_gyr].
H_V_2M = np.eye(2)
#: Variant -> measurement rows.
VARIANT_ROWS = {"KF2s2m": "2m", "KF2s3m": "3m", "KF2s4m": "4m", "EKF5s4m": "4m"}


def build_kernel(variant: str, R_v, Ts: float, Q=None, P0=None):
    """Kernel for a bag replay.  ``'KF2s3m'``: :class:`CascadeModelsKF` (Alg 8/12) with the custom
    ``H_V_3M`` and the exact pose covariance (5.42); ``'KF2s2m'`` the same without the odometry yaw
    rate (``H_V_2M``); ``'KF2s4m'`` / ``'EKF5s4m'``: ``make_filter``
    (Alg 8/12 with the cheap (5.42) form of that variant, Alg 6/10), z_v of 4 rows with the compass
    rate.  Q/R/P0 overridden with SI values for these robots (``Q_SPECTRAL`` * Ts, R_v from the messages)."""
    from evloc_drake.estimation.filters import CascadeModelsKF
    from evloc_drake.estimation.variants import make_filter

    Qk = np.asarray(Q_SPECTRAL if Q is None else Q, float) * Ts
    P0 = np.asarray(P0_DEFAULT if P0 is None else P0, float)
    Rp = np.ones(3)
    if variant in ("KF2s3m", "KF2s2m"):
        k = CascadeModelsKF("differential", Q=Qk, R_v=np.asarray(R_v, float), R_p=Rp, P0=P0, Ts=Ts,
                            H_v=H_V_3M if variant == "KF2s3m" else H_V_2M, approx_pose_cov=False)
        k.variant = variant
        return k
    if variant in ("KF2s4m", "EKF5s4m"):
        return make_filter(variant, Ts=Ts, qr={"Q": Qk, "R_v": np.asarray(R_v, float), "R_p": Rp, "P0": P0})
    raise ValueError(f"unknown variant {variant!r}; allowed {sorted(VARIANT_ROWS)}")


def fuse(data: BagData, variant: str = "KF2s3m", heading: bool = False, project_pitch: bool = True,
         gps=None, trigger: str = "none", ra_lim=None, robot_area: float = HUSKY_AREA, Q=None,
         timing: bool = True):
    """Odometry + IMU fusion of a bag with one variant (see :func:`replay` for ``gps``/``trigger``).

    The initial pose is (0, 0, heading of the first IMU orientation): robot_localization's tests start
    at the origin with the IMU's orientation, so the frames coincide.  ``heading=True`` also fuses the
    IMU orientation as an absolute heading at every IMU sample (what robot_localization's test
    configuration does); ``False`` uses only rates (odometry v, w and the gyro, plus the compass rate
    for the 4m variants)."""
    t, Z, R, Ts = imu_grid(data, VARIANT_ROWS[variant], project_pitch)
    k = build_kernel(variant, R, Ts, Q=Q)
    x0 = np.zeros(k.n)
    x0[2] = data.imu_yaw[0]
    hd = (data.imu_yaw, data.imu_var_yaw) if heading else None
    out = replay(k, t, Z, x0, heading=hd, gps=gps, trigger=trigger, ra_lim=ra_lim,
                 robot_area=robot_area, timing=timing)
    out["kernel"] = k
    out["Ts"] = Ts
    return out


def gps_experiment(data: BagData, variant: str = "KF2s3m", ra_lims: Sequence[float] = (5, 10, 20, 40, 80),
                   window: float = 30.0, robot_area: float = HUSKY_AREA, timing: bool = True):
    """GPS as the global sensor, evaluated against held-out fixes.

    The GPS is the best reference in the bag, **not ground truth** (its reported sigma is 0.9 m per
    axis, SBAS).  Fixes are put in the odometry frame by :func:`gps_in_odom_frame` (heading offset and
    translation fitted on the first ``window`` s of motion against the odometry + IMU estimate).
    Even-indexed fixes are the correction set, odd-indexed fixes after the alignment window are the
    evaluation set (never fused).  Runs: odometry + IMU only (rates; and with the IMU orientation as
    absolute heading, robot_localization's configuration); time-based (every correction fix);
    event-based (a correction fix is fused only if R_A > R_A,lim) for each ``ra_lims``.
    Returns ``(rows, info)``; each row: method, ra_lim, fixes used, RMSE vs the evaluation fixes,
    max error, final error, mean NIS, us/step."""
    base = fuse(data, variant, timing=timing)
    xy, cov, info = gps_in_odom_frame(data, base["t"], base["pose"][:, :2], window=window)
    idx = np.arange(len(data.gps_t))
    valid = data.gps_status >= 0
    corr = (idx % 2 == 0) & valid
    ev = (idx % 2 == 1) & valid & (data.gps_t > info["t_align_end"])
    g = (data.gps_t[corr], xy[corr], cov[corr])
    corr_idx = np.flatnonzero(corr)

    def score(name, lim, r):
        ex = np.interp(data.gps_t[ev], r["t"], r["pose"][:, 0]) - xy[ev, 0]
        ey = np.interp(data.gps_t[ev], r["t"], r["pose"][:, 1]) - xy[ev, 1]
        e = np.hypot(ex, ey)
        return {"method": name, "ra_lim": lim, "fixes": int(len(r["gps_used"])),
                "rmse": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max()), "final": float(e[-1]),
                "nis": float(r["nis"].mean()) if len(r["nis"]) else float("nan"),
                "us_per_step": r["us_per_step"], "used_idx": corr_idx[r["gps_used"]] if len(r["gps_used"]) else r["gps_used"]}

    rows = [score("odometry+IMU only", None, base),
            score("odometry+IMU, IMU-orientation heading", None, fuse(data, variant, heading=True, timing=timing))]
    rows.append(score("time-based (every correction fix)", None,
                      fuse(data, variant, gps=g, trigger="time", robot_area=robot_area, timing=timing)))
    for lim in ra_lims:
        rows.append(score("event-based R_A > R_A,lim", float(lim),
                          fuse(data, variant, gps=g, trigger="event", ra_lim=float(lim),
                               robot_area=robot_area, timing=timing)))
    info.update({"n_fixes": int(len(idx)), "n_correction": int(corr.sum()), "n_eval": int(ev.sum()),
                 "gps_sigma": float(np.sqrt(np.median(cov[:, 0, 0]))),
                 "gps_sigma_range": (float(np.sqrt(cov[:, 0, 0].min())), float(np.sqrt(cov[:, 0, 0].max())))})
    return rows, info
