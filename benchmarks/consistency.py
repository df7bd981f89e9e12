"""Consistency matrix of the default filters (issue #9): mean 2-D NEES and RMSE over paths, speeds,
true sensor noise, robots and global sensors.

    python benchmarks/consistency.py                  # the quick subset (40 rows, 3 seeds each)
    python benchmarks/consistency.py --full           # every cell (4 paths x 3 speeds x 3 noises x 2 robots x 2 sensors)
    python benchmarks/consistency.py --full --noise 1     # every cell at the assumed noise
    python benchmarks/consistency.py --full --noise 1 --speed 0.28 --sensor gps   # one slice of it
    python benchmarks/consistency.py --duration 600 --seeds 5 --jobs 2
    python benchmarks/consistency.py --full --noise 3 --only-adaptive     # the x3 goal's rows only
    python benchmarks/consistency.py --full --paths lemniscate polar_rose double_diagonal_square --speed 0.21 \
        --noise 1 --seed 11 --duration 200 --jobs 2                        # held out: other paths, speed, seeds

Each cell runs the default profile's local filter and its EBGC (KF2s4m on the differential robot,
KF2e4m on the Ackermann) and, at noise x3 (every noise with ``--adaptive``), both with
``filter.adaptive_noise=true``. "Noise xk"
scales every true sensor noise (gyro, accelerometer, compass, camera, GPS) by k against the values the
filter's R was chosen for.

A row's NEES is the Monte Carlo average over ``--seeds`` runs (seeds seed .. seed+N-1) of each run's
mean 2-D NEES (the average NEES of Bar-Shalom et al., "Estimation with Applications to Tracking and
Navigation", 2001, §5.4.2); 2 is consistent. Each seed is another robot: the default profile draws its
calibration errors from the priors the filter assumes (``robot.calibration: drawn``). A single run's
time average cannot be the test: the calibration errors are constant over a run, so a local-only run's
NEES is one draw of them and spreads over a factor of ten between seeds. The "min/max" columns show
the spread over the seeds. The differential robots' wheels also slip as the filter's prior says
(``robot.wheel_slip`` = ``WHEEL_SLIP_PRIOR``, 1e-5 m): a plant that does not slip makes every
distance-dominated cell underconfident (at 0.28 m/s on the GPS track the slip prior is 75 % of the pose
covariance after 200 s).

GPS cells run on a 20 m track with R_A,lim = ``GPS_RA_LIM`` (the shipped GPS diagram's 400): the default
profile carries the GPS bias as a consider state of the fix (``filter.fix_bias: consider``), so its
covariance cannot fall below the bias's, and a lower limit would ask at every step.

Prints one line per row and the goals of the issue: mean NEES in [0.5, 4] at x1, EBGC RMSE <= 0.06 m in
camera cells (the seeds' mean), adaptive NEES <= 4 at x3.
"""
import argparse
import itertools

import numpy as np

from evloc_drake.models.navigation import PATHS as PATH_REGISTRY
from evloc_drake.models.odometry_error import WHEEL_SLIP_PRIOR
from evloc_drake.scenarios.builder import run_scenario
from evloc_drake.scenarios.config import ConfigError, Scenario, apply_overrides
from evloc_drake.scenarios.parallel import run_all

PATHS = ("square", "circle", "double_square", "rectangle")
PATH_NAMES = tuple(PATH_REGISTRY)
SPEEDS = (0.07, 0.14, 0.28)
NOISE = (0.5, 1.0, 3.0)
ROBOTS = ("differential", "ackermann")
SENSORS = ("camera", "gps")
NOISE_FIELDS = ("gyro_noise", "accel_noise", "compass_noise", "camera_noise_xy", "camera_noise_theta", "gps_noise")
#: R_A,lim of the GPS cells: the shipped GPS diagram's value (diagrams/ackermann_gps_outdoor.yaml), about
#: twice the ellipse one fix leaves (white sigma 0.5 m 8/N_sat at N_sat = 9 plus the 0.21 m bias, R_A 210-270);
#: below the bias's own R_A (37-47) an honest covariance can never fall, and the trigger would ask every step
GPS_RA_LIM = 400.0
NEES_GOAL = (0.5, 4.0)
RMSE_GOAL = 0.06


def cell_overrides(path, speed, noise, robot, sensor, duration, seed):
    base = Scenario()
    sets = [f"duration={duration}", f"seed={seed}", "profile=default", f"robot.kind={robot}",
            f"filter.name={'KF2s4m' if robot == 'differential' else 'KF2e4m'}", f"navigation.path={path}",
            f"navigation.speed={speed}", f"global_sensor={sensor}", "log_period=0.25",
            "robot.calibration=drawn"]
    if robot == "differential":          # its wheels slip as the filter's prior says (models/odometry_error.py)
        sets.append(f"robot.wheel_slip={WHEEL_SLIP_PRIOR}")
    size = 2.0 if sensor == "camera" else 20.0           # GPS: an outdoor track (0.5 m fixes)
    sets.append(f"navigation.size={size}")
    if sensor == "gps":
        sets += ["link.kind=usb", f"trigger.ra_lim={GPS_RA_LIM}"]
    for f in NOISE_FIELDS:
        sets.append(f"sensors.{f}={getattr(base.sensors, f) * noise}")
    return sets


def quick_cells():
    cells = [(p, s, 1.0, r, "camera") for p in PATHS for s in SPEEDS for r in ROBOTS if p == "square" or s == 0.14]
    cells += [("square", 0.14, k, r, "camera") for k in (0.5, 3.0) for r in ROBOTS]
    cells += [("square", 0.14, 1.0, r, "gps") for r in ROBOTS]
    return cells


def rows_of(cells, adaptive_everywhere=False):
    """``(cell, row label, the filter's overrides)`` per cell and filter; the adaptive filters at x3
    (at every noise with ``adaptive_everywhere``)."""
    rows = []
    for c in cells:
        name = "/".join(str(v) for v in c)
        rows.append((c, f"{name} local", ["trigger.kind=none"]))
        rows.append((c, f"{name} EBGC", []))
        if c[2] == 3.0 or adaptive_everywhere:
            rows.append((c, f"{name} local adaptive", ["trigger.kind=none", "filter.adaptive_noise=true"]))
            rows.append((c, f"{name} EBGC adaptive", ["filter.adaptive_noise=true"]))
    return rows


def _run(item):
    label, sets = item
    r = run_scenario(apply_overrides(Scenario(), sets), label=label)
    m = r.metrics
    return dict(label=label, rmse=m.rmse, nees=m.mean_nees, band=m.nees_in_band, queries=m.global_queries)


def summarise(label, runs):
    """One row from its seeds' runs: Monte Carlo means, and the NEES spread over the seeds."""
    nees = np.array([r["nees"] for r in runs], float)
    return dict(label=label, rmse=float(np.mean([r["rmse"] for r in runs])), nees=float(np.mean(nees)),
                nees_min=float(np.min(nees)), nees_max=float(np.max(nees)),
                band=float(np.mean([r["band"] for r in runs])), queries=float(np.mean([r["queries"] for r in runs])),
                seeds=len(runs))


def _row_kind(label):
    """``(noise, sensor, ebgc, adaptive)`` of a row label ("path/speed/noise/robot/sensor filter")."""
    parts = label.split()[0].split("/")
    return float(parts[2]), parts[4], "EBGC" in label, "adaptive" in label


def has_goal(row) -> bool:
    """The issue's goals cover this row: every row at x1, the adaptive rows at any noise."""
    noise, _, _, adaptive = _row_kind(row["label"])
    return noise == 1.0 or adaptive


def goal_failures(row):
    """The issue's goals this row misses (strings; empty if it meets them)."""
    label, fails = row["label"], []
    noise, sensor, ebgc, adaptive = _row_kind(label)
    lo, hi = NEES_GOAL
    if noise == 1.0 and not (lo <= row["nees"] <= hi):
        fails.append(f"{label}: NEES {row['nees']:.2f} outside [{lo}, {hi}]")
    if noise == 1.0 and ebgc and sensor == "camera" and not (row["rmse"] <= RMSE_GOAL):
        fails.append(f"{label}: RMSE {row['rmse']:.3f} > {RMSE_GOAL} m")
    if adaptive and not (row["nees"] <= hi):
        fails.append(f"{label}: adaptive NEES {row['nees']:.2f} > {hi}")
    return fails


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="every cell (default: a quick subset)")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=1, help="first seed")
    ap.add_argument("--seeds", type=int, default=3, help="Monte Carlo runs per row (seed, seed+1, ...)")
    ap.add_argument("--noise", type=float, nargs="+", default=None,
                    help="only these noise factors (e.g. --full --noise 1: the x1 matrix; with --full any factor)")
    ap.add_argument("--speed", type=float, nargs="+", default=None,
                    help="only these speeds [m/s] (with --full: these speeds, any value)")
    ap.add_argument("--paths", nargs="+", default=None, metavar="PATH",
                    help=f"with --full: these paths instead of {', '.join(PATHS)} (any of {', '.join(PATH_NAMES)})")
    ap.add_argument("--sensor", choices=SENSORS, nargs="+", default=None, help="only these global sensors")
    ap.add_argument("--robot", choices=ROBOTS, nargs="+", default=None, help="only these robots")
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--adaptive", action="store_true", help="adaptive filters in every cell (default: at x3)")
    ap.add_argument("--only-adaptive", action="store_true",
                    help="only the adaptive rows (their goal; the default filters' rows at x3 have none)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a scenario override applied to every run after the cell's own (repeatable), "
                         "e.g. --set filter.R_p=[1.5e-4,1.5e-4,1e-4]")
    ns = ap.parse_args(argv)
    if ns.seeds < 1:
        ap.error("--seeds must be at least 1")
    if ns.paths and not ns.full:
        ap.error("--paths needs --full")
    bad = [p for p in ns.paths or () if p not in PATH_NAMES]
    if bad:
        ap.error(f"--paths {' '.join(bad)}: unknown; allowed: {', '.join(PATH_NAMES)}")
    if any(not (0.0 < v <= 1.0) for v in ns.speed or ()):
        ap.error(f"--speed {ns.speed}: each speed in (0, 1] m/s")
    if any(not (0.0 < k <= 100.0) for k in ns.noise or ()):
        ap.error(f"--noise {ns.noise}: each factor in (0, 100]")
    uniq = lambda v: list(dict.fromkeys(v)) if v else v          # a value given twice is one axis value
    ns.paths, ns.speed, ns.noise = uniq(ns.paths), uniq(ns.speed), uniq(ns.noise)
    if ns.full:
        cells = list(itertools.product(ns.paths or PATHS, ns.speed or SPEEDS, ns.noise or NOISE, ROBOTS, SENSORS))
    else:
        cells = quick_cells()
    if ns.noise and not ns.full:
        cells = [c for c in cells if c[2] in ns.noise]
        if not cells:
            ap.error(f"--noise {ns.noise}: no cell has that noise factor; the matrix has {', '.join(map(str, NOISE))}")
    if ns.speed and not ns.full:
        cells = [c for c in cells if c[1] in ns.speed]
        if not cells:
            ap.error(f"--speed {ns.speed}: no cell has that speed; the matrix has {', '.join(map(str, SPEEDS))}")
    if ns.sensor:
        cells = [c for c in cells if c[4] in ns.sensor]
    if ns.robot:
        cells = [c for c in cells if c[3] in ns.robot]
    if not cells:
        ap.error("no cell is left after the filters")
    rows = rows_of(cells, ns.adaptive)
    if ns.only_adaptive:
        rows = [r for r in rows if "adaptive" in r[1]]
        if not rows:
            ap.error("--only-adaptive: no adaptive row is left (they run at x3, or everywhere with --adaptive)")
    items = []
    for c, label, extra in rows:
        for k in range(ns.seeds):
            items.append((f"{label} seed {ns.seed + k}",
                          cell_overrides(*c, ns.duration, ns.seed + k) + extra + list(ns.set)))
    if ns.set:                              # every run's overrides: a filter may not suit every cell's robot
        for name, sets in items:
            try:
                apply_overrides(Scenario(), sets)
            except (ConfigError, ValueError) as e:
                ap.error(f"--set: {name.rsplit(' seed ', 1)[0]}: {e}")
    res = run_all(_run, items, jobs=ns.jobs, label=lambda it: it[0])
    out = [summarise(label, res[i * ns.seeds:(i + 1) * ns.seeds]) for i, (_, label, _) in enumerate(rows)]
    print(f"\n{ns.seeds} seed(s) per row, {ns.duration:.0f} s runs; NEES = mean over the seeds of each run's mean "
          f"2-D NEES (2 is consistent)" + (f"; overrides: {' '.join(ns.set)}" if ns.set else ""))
    print(f"{'cell (path/speed/noise/robot/sensor) filter':<52} {'RMSE [m]':>8} {'NEES':>7} {'min':>6} {'max':>6} "
          f"{'in band':>7} {'queries':>7}")
    fails, no_goal = [], 0
    for r in out:
        print(f"{r['label']:<52} {r['rmse']:8.4f} {r['nees']:7.2f} {r['nees_min']:6.2f} {r['nees_max']:6.2f} "
              f"{r['band']:7.2f} {r['queries']:7.1f}")
        fails += goal_failures(r)
        no_goal += not has_goal(r)
    n_fail_rows = len({f.split(':')[0] for f in fails})
    checked = len(out) - no_goal
    print(f"\n{checked - n_fail_rows} of {checked} rows with a goal meet the goals" + (":" if fails else ".")
          + (f" ({no_goal} rows have no goal: the default filters away from x1)" if no_goal else ""))
    for f in fails:
        print("  FAIL " + f)
    return 0 if not fails else 1


if __name__ == "__main__":
    raise SystemExit(main())
