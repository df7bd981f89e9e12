"""coop5 with ``coop.fusion: luft`` in the Drake group diagram, against the thesis TCLA (kf).

    python benchmarks/coop_luft_diagram.py [--seeds 1 2 3] [--duration S]
    python benchmarks/coop_luft_diagram.py --pair [--seeds 1 2]

Rows: TCLA-luft and ECLA-luft 3.73 of diagrams/coop5_linear.yaml through the diagram's network (one-step
delivery), and the thesis TCLA.  The numpy loop on the same plant data, exchanges within the step, is
``python benchmarks/coop_luft.py``.
``--pair``: two limited robots side by side (1 m apart, in D_r the whole time) and the advanced robot 7 m
away (beyond C_r), 60 s: every relative measurement leaves the pair's common drift unobserved, the case
where fusing as if independent is worst.
Columns: group RMSE (limited robots), mean position NEES, messages (sent + received), refused (validator,
sensor and factor refusals).
"""
import copy
import sys
import time
from pathlib import Path

DIAGRAM = Path(__file__).resolve().parent.parent / "diagrams" / "coop5_linear.yaml"
ROWS = (("TCLA (thesis, kf)", ["coop.method=tcla"]), ("TCLA-luft", ["coop.method=tcla", "coop.fusion=luft"]),
        ("ECLA-luft 3.73", ["coop.method=ecla", "coop.fusion=luft", "coop.ra_lim=3.73"]))


def pair_scenario(base):
    from evloc_drake.scenarios.coop import CoopRobot
    sc = copy.deepcopy(base)
    sc.robots = [CoopRobot(x0=[1.0, 1.0, 0.0], goal=[11.0, 1.0], speed=0.15, advanced=True),
                 CoopRobot(x0=[1.0, 8.0, 0.0], goal=[11.0, 8.0], speed=0.15),
                 CoopRobot(x0=[1.0, 9.0, 0.0], goal=[11.0, 9.0], speed=0.15)]
    sc.duration = 60.0
    return sc


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the diagram's)")
    ap.add_argument("--pair", action="store_true", help="two limited robots alone (60 s)")
    a = ap.parse_args(argv)
    from evloc_drake.scenarios.coop import apply_coop_overrides, load_coop_experiment, run_coop
    base = load_coop_experiment(DIAGRAM).scenario
    rows = ROWS + ((("DR", ["coop.method=none"]),) if a.pair else ())
    print(f"{'seed':>4s} {'row':20s} {'RMSE m':>7s} {'NEES':>8s} {'msgs':>7s} {'refused':>7s} {'wall s':>6s}")
    for seed in a.seeds:
        sc0 = pair_scenario(base) if a.pair else base
        extra = [f"seed={seed}"] + ([f"duration={a.duration}"] if a.duration else [])
        for label, sets in rows:
            t0 = time.perf_counter()
            g = run_coop(apply_coop_overrides(sc0, sets + extra)).group()
            print(f"{seed:4d} {label:20s} {g['rmse']:7.3f} {g['nees']:8.2f} {g['messages']:7d} {g['refused']:7d} "
                  f"{time.perf_counter() - t0:6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
