"""robot_localization's regression bags replayed into our kernels.

    python benchmarks/robot_localization_bags.py [--data DIR] [--ra-lims 5,10,20,40,80]
        [--window 30] [--gps-variants KF2s3m,EKF5s4m]

Needs the ``rosbags`` package and the bags (``$EVLOC_DATA/robot_localization`` or ``shared/data``
beside the checkout; ``--data DIR`` points at the folder holding test1.bag/test2.bag).

Table 1 (per bag): our odometry + IMU fusion, stepped at the IMU rate with the latest odometry held
(:mod:`evloc_drake.data.rosbag`), final (x, y) against robot_localization's EKF (and, for test1, UKF)
endpoints, the distance, whether it is within their test tolerance, and the kernel's cost per step
(local step + the heading correction when fused; kernel calls only, best of 5 over 2000 steps).
Variants: KF2s3m = Alg 8/12 local KF on [v, w] with z_v = [v_odom, w_odom, w_gyr] (custom H_v) and the
(3.11) pose model; KF2s4m / EKF5s4m = ``make_filter`` variants (Alg 8/12, Alg 6/10) with z_v = [v_odom,
w_odom, w_gyr, w_comp], w_comp the rate of the IMU-orientation heading; KF2s2m = KF2s3m without the
odometry yaw rate (z_v = [v_odom, w_gyr]).  "rates" uses only rates;
"+ IMU heading" also fuses the IMU orientation as an absolute heading (heading-only global correction
at every IMU sample), which is what robot_localization's test configuration does (imu0_config fuses
roll, pitch, yaw).  The speed is projected with the IMU pitch (planar model; "no pitch" row without).

Table 2 (test1): the GPS as the global sensor, evaluated on held-out fixes (see
:func:`evloc_drake.data.rosbag.gps_experiment`).  The GPS is the best reference in the bag, not ground
truth.  Accuracy per message: RMSE vs the held-out fixes and the number of GPS fixes fused.  NIS is
the mean normalised innovation squared of the fused fixes (2 if the filter's P_xy is consistent).
"""
from __future__ import annotations

import argparse
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from evloc_drake.data import rosbag as rb

#: robot_localization's endpoints and tolerances (its test launch files; shared/data/README.md).
REFERENCE = {
    "test1.bag": {"EKF": (-40.0454, -76.9988, 1.0452), "UKF": (-39.7333, -76.9820, 1.2910)},
    "test2.bag": {"EKF": (1.0206, 3.4292, 0.1383)},
}

ENDPOINT_RUNS = [
    ("KF2s3m", "rates", False, True),
    ("KF2s2m", "rates, no w_odom", False, True),
    ("KF2s4m", "rates", False, True),
    ("EKF5s4m", "rates", False, True),
    ("KF2s3m", "+ IMU heading", True, True),
    ("KF2s4m", "+ IMU heading", True, True),
    ("EKF5s4m", "+ IMU heading", True, True),
    ("KF2s3m", "+ IMU heading, no pitch", True, False),
]


def kernel_cost(data, variant, heading, pitch, steps=2000, repeats=5):
    """Best-of-``repeats`` kernel cost per step [us] over the first ``steps`` grid steps (the full runs'
    own timings swing by 2x on a shared machine)."""
    t, Z, R, Ts = rb.imu_grid(data, rb.VARIANT_ROWS[variant], pitch)
    n = min(steps + 1, len(t))
    k = rb.build_kernel(variant, R, Ts)
    x0 = np.zeros(k.n)
    x0[2] = data.imu_yaw[0]
    hd = (data.imu_yaw[:n], data.imu_var_yaw[:n]) if heading else None
    return min(rb.replay(k, t[:n], Z[:n], x0, heading=hd)["us_per_step"] for _ in range(repeats))


def endpoint_table(name, data):
    ref = REFERENCE[name]
    cols = list(ref)
    hdr = f"{'filter':<10} {'fusion':<24} {'final x':>9} {'final y':>9}"
    for c in cols:
        hdr += f" {'d ' + c + ' [m]':>10} {'<= tol?':>8}"
    hdr += f" {'us/step':>8}"
    print(hdr)
    print("-" * len(hdr))

    def line(f, fus, xy, us):
        s = f"{f:<10} {fus:<24} {xy[0]:9.3f} {xy[1]:9.3f}"
        for c in cols:
            rx, ry, tol = ref[c]
            d = math.hypot(xy[0] - rx, xy[1] - ry)
            s += f" {d:10.3f} {('yes' if d <= tol else f'no ({d / tol:.1f}x)'):>8}"
        s += f" {us:8.1f}" if us is not None else f" {'-':>8}"
        print(s)

    _, dr = rb.odometry_dead_reckoning(data, theta0=float(data.imu_yaw[0]))
    line("odometry", "wheel v, w only", dr[-1, :2], None)
    out = {}
    for variant, label, heading, pitch in ENDPOINT_RUNS:
        r = rb.fuse(data, variant, heading=heading, project_pitch=pitch, timing=False)
        line(variant, label, r["pose"][-1, :2], kernel_cost(data, variant, heading, pitch))
        out[(variant, label)] = r
    for c in cols:
        rx, ry, tol = ref[c]
        print(f"robot_localization {c}: x={rx}, y={ry}, tolerance {tol} m")
    print(f"steps {len(data.imu_t) - 1} at Ts = {np.median(np.diff(data.imu_t)) * 1e3:.2f} ms; "
          f"R_base_imu from {data.mounting.get('source')}; up axis {data.mounting.get('up_axis', 'z')}, "
          f"forward {data.mounting.get('forward_axis', 'x')}")
    return out


def gps_table(data, variant, ra_lims, window):
    rows, info = rb.gps_experiment(data, variant, ra_lims=ra_lims, window=window, timing=False)
    print(f"[{variant}] ENU at the first fix, rotated into the odometry frame: heading offset "
          f"{math.degrees(info['phi']):.2f} deg, translation ({info['c'][0]:.2f}, {info['c'][1]:.2f}) m, "
          f"fitted on the {info['n_align']} fixes of the first {window:.0f} s of motion against the "
          f"odometry+IMU estimate.  {info['n_fixes']} fixes: {info['n_correction']} offered for correction "
          f"(even), {info['n_eval']} held out for evaluation (odd, after the alignment window); "
          f"median GPS sigma {info['gps_sigma']:.2f} m per axis (per-fix message covariance, "
          f"{info['gps_sigma_range'][0]:.1f}-{info['gps_sigma_range'][1]:.1f} m).  R_A uses A_robot = "
          f"{rb.HUSKY_AREA:.3f} m^2 (Husky 0.99 x 0.67 m); R_A,lim = L corresponds to a circular sigma of "
          f"sqrt(L A_robot / (9 pi)).")
    time_fixes = next(r["fixes"] for r in rows if r["method"].startswith("time"))
    hdr = (f"{'method':<40} {'R_A,lim':>7} {'sigma_eq':>8} {'fixes':>6} {'% time':>7} {'RMSE [m]':>9} "
           f"{'max [m]':>8} {'final [m]':>9} {'NIS':>6}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        lim = r["ra_lim"]
        sig = math.sqrt(lim * rb.HUSKY_AREA / (9 * math.pi)) if lim else None
        print(f"{r['method']:<40} {('-' if lim is None else f'{lim:g}'):>7} "
              f"{('-' if sig is None else f'{sig:.2f}'):>8} {r['fixes']:6d} "
              f"{100.0 * r['fixes'] / time_fixes:6.1f}% {r['rmse']:9.3f} {r['max']:8.3f} {r['final']:9.3f} "
              f"{r['nis']:6.2f}")
    return rows


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="folder with test1.bag / test2.bag")
    ap.add_argument("--ra-lims", default="5,10,20,40,80")
    ap.add_argument("--window", type=float, default=30.0, help="alignment window [s of motion]")
    ap.add_argument("--gps-variants", default="KF2s3m,EKF5s4m")
    a = ap.parse_args(argv)
    if not rb.rosbags_available():
        print("rosbags is not installed: pip install 'rosbags>=0.10'")
        return 2
    lims = [float(s) for s in a.ra_lims.split(",") if s]
    data = {}
    for name in REFERENCE:
        p = (a.data / name) if a.data else rb.find_bag(name)
        if p is None or not Path(p).is_file():
            print(f"{name} not found (set EVLOC_DATA or pass --data)")
            return 2
        data[name] = rb.load_odom_imu_gps(p)
    for name, d in data.items():
        print(f"\n== Table 1: {name} ({d.duration:.0f} s, odometry {len(d.odom_t)} msgs, IMU {len(d.imu_t)} msgs), "
              f"final position vs robot_localization")
        endpoint_table(name, d)
    d = data["test1.bag"]
    if len(d.gps_t):
        print("\n== Table 2: test1.bag, GPS as the global sensor (reference, NOT ground truth), accuracy per message")
        for v in [s for s in a.gps_variants.split(",") if s]:
            gps_table(d, v, lims, a.window)
            print()
    print("command:", " ".join(shlex.quote(s) for s in [sys.executable, *sys.argv]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
