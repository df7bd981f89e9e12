"""coop5 (thesis §11.1) with the decentralized fusion of Luft et al. on the group plant's recorded data.

    python benchmarks/coop_luft.py [--seeds 1 2 3] [--duration S] [--reference]
    python benchmarks/coop_luft.py --diagram diagrams/coop10_braitenberg.yaml --ra-lims 0.2 7 --seeds 1
    python benchmarks/coop_luft.py ... --third-party luft      (Luft et al.'s approximation alone)

For each seed: the group plant of diagrams/coop5_linear.yaml is simulated alone and its outputs (true
state, measured odometry, detections) recorded at every step; TCLA and ECLA (R_A,lim 3.73, the diagram's)
with the Luft fusion run on them (estimation/luft_group.py; exchanges delivered within the step; ECLA with
the diagram's opportunistic exchange, f = 0.1).
``--diagram`` another coop diagram (coop10: the sweep's ends with ``--ra-lims 0.2 7``; ECLA then with that
diagram's opportunistic fraction, 0, and with every detected neighbour, not only the best).
``--reference`` also runs the diagram's thesis TCLA (kalman) on the same seed, through its network.
``--third-party``: the cross terms with robots outside an exchanging pair, ``bound`` (default,
``LuftRobot.bounded_prior``) or ``luft`` (Luft et al.'s approximation alone).
``--first-order``: pair updates without the second-order noise term of the range/bearing model (the state
before it; ``LuftGroupConfig.second_order``).
``--audit``: also the expected NEES, trace(P^-1 Sigma) with Sigma the estimator's actual error covariance to
first order (its own Jacobians and gains over the whole team, ``luft_group.run(audit=True)``; slow): what the
fusion itself gets wrong, before the nonlinearity.
Columns: group RMSE (root mean of the limited robots' RMSE^2), mean position NEES of the limited robots,
messages (sent + received), bytes.
"""
import sys
import time
from pathlib import Path

import numpy as np

from evloc_drake.estimation import luft_group as lg

DIAGRAM = Path(__file__).resolve().parent.parent / "diagrams" / "coop5_linear.yaml"


def record(sc):
    """Simulate the scenario's GroupPlant alone; its outputs at every step k (before the event at t_k)."""
    from pydrake.systems.analysis import Simulator
    from evloc_drake.scenarios.coop import make_spec
    from evloc_drake.systems.group import GroupPlant
    spec = make_spec(sc)
    plant = GroupPlant(spec)
    sim = Simulator(plant)
    ctx = sim.get_mutable_context()
    sim.Initialize()
    N, K = spec.N, int(round(sc.duration / sc.Ts))
    X = np.zeros((K, N, 5))
    odo = np.zeros((K, N, 2))
    rho = np.zeros((K, N, N))
    phi = np.zeros((K, N, N))
    ports = [plant.GetOutputPort(n) for n in ("state", "odometry", "detections")]
    for k in range(K):
        sim.AdvanceTo(k * sc.Ts)
        X[k] = ports[0].Eval(ctx).reshape(N, 5)
        odo[k] = ports[1].Eval(ctx).reshape(N, 2)
        d = ports[2].Eval(ctx)
        rho[k], phi[k] = d[:N * N].reshape(N, N), d[N * N:].reshape(N, N)
    nz = dict(a_v=spec.a_v, b_v=spec.b_v, a_w=spec.a_w, b_w=spec.b_w, q_p=spec.q_p, sigma_rho=spec.sigma_rho,
              sigma_phi=spec.sigma_phi, P0=spec.P0)
    return lg.GroupRecord(sc.Ts, X, odo, rho, phi, spec.advanced.copy(), spec.detection_range.copy(),
                          spec.comm_range, nz), spec


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: the diagram's)")
    ap.add_argument("--reference", action="store_true", help="also the diagram's thesis TCLA")
    ap.add_argument("--diagram", type=Path, default=DIAGRAM, help="a coop diagram (default coop5_linear)")
    ap.add_argument("--ra-lims", type=float, nargs="+", default=None,
                    help="ECLA R_A,lim values (default: the diagram's coop.ra_lim)")
    ap.add_argument("--third-party", choices=("bound", "luft"), default="bound",
                    help="cross terms with robots outside a pair (default bound)")
    ap.add_argument("--first-order", action="store_true",
                    help="pair updates without the second-order noise term (LuftGroupConfig.second_order)")
    ap.add_argument("--audit", action="store_true", help="also the first-order expected NEES (slow)")
    a = ap.parse_args(argv)
    from dataclasses import replace
    from evloc_drake.scenarios.coop import load_coop_experiment, run_coop
    exp = load_coop_experiment(a.diagram)
    ra_lims = a.ra_lims or [exp.scenario.coop.ra_lim]
    print(f"{'seed':>4s} {'row':22s} {'RMSE m':>7s} {'NEES':>7s} {'msgs':>7s} {'bytes':>9s} {'wall s':>6s}")
    for seed in a.seeds:
        sc = replace(exp.scenario, seed=seed)
        if a.duration:
            sc = replace(sc, duration=a.duration)
        t0 = time.perf_counter()
        rec, spec = record(sc)
        print(f"{seed:4d} {'(plant recorded)':22s} {'':7s} {'':7s} {'':7s} {'':9s} {time.perf_counter() - t0:6.1f}",
              flush=True)
        tcla_msgs = None
        rows = [("TCLA-luft", lg.LuftGroupConfig(method="tcla", third_party=a.third_party,
                                                    second_order=not a.first_order))] + [
            (f"ECLA-luft {lim:g}", lg.LuftGroupConfig(method="ecla", ra_lim=lim, robot_area=spec.robot_area,
                                                       opportunistic_fraction=spec.opportunistic_fraction,
                                                       third_party=a.third_party,
                                                       second_order=not a.first_order))
            for lim in ra_lims]
        for label, cfg in rows:
            t0 = time.perf_counter()
            g = lg.run(rec, cfg, audit=a.audit).group()
            tcla_msgs = g["messages"] if cfg.method == "tcla" else tcla_msgs
            frac = f"  ({100 * g['messages'] / tcla_msgs:.1f} % of TCLA-luft)" if cfg.method == "ecla" and tcla_msgs else ""
            print(f"{seed:4d} {label:22s} {g['rmse']:7.3f} {g['nees']:7.2f} {g['messages']:7d} {g['bytes']:9d} "
                  f"{time.perf_counter() - t0:6.1f}{frac}"
                  + (f"  expected NEES {g['expected_nees']:.2f}" if a.audit else ""), flush=True)
        if a.reference:
            from evloc_drake.scenarios.coop import apply_coop_overrides
            t0 = time.perf_counter()
            r = run_coop(apply_coop_overrides(sc, ["coop.method=tcla"]), label="TCLA")
            g = r.group()
            print(f"{seed:4d} {'TCLA (thesis, kalman)':22s} {g['rmse']:7.3f} {g['nees']:7.2f} {g['messages']:7d} "
                  f"{g['bytes']:9d} {time.perf_counter() - t0:6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
