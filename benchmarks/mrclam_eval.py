"""MRCLAM dataset replay: dead reckoning vs TCLA vs ECLA (an R_A,lim grid) vs ECLA with covariance
intersection, plus the thesis-form references (TCLA with the plain stacked update, ECLA-rb without
batching or pushes).  Prints a table (method, pooled position RMSE of the non-advanced robots at the
ground-truth stamps, improvement over dead reckoning, messages = sent + received summed over robots,
% of TCLA's, bytes on the medium, mean 2-D position NEES, cooperative corrections), the Pareto front
(RMSE vs messages) of the ECLA rows, whether the issue's targets are met, and the command.

    python benchmarks/mrclam_eval.py [--data DIR] [--advanced 1] [--ra-lims 0.5,1,2,4,8,16,32]
        [--ci-lims 2,8] [--push-interval 5] [--no-push] [--duration S] [--per-robot] [--out DIR]
        [--landmarks] [--no-luft]

``--landmarks`` replays DR, TCLA and ECLA with fusion='luft' and the landmark mode (``--advanced ''`` for
none; the camera model of estimation/landmark_fusion.py); ``--no-luft`` leaves the fusion='luft' rows out.  ``--per-robot`` adds per-robot RMSE and messages; ``--out DIR`` writes CoLo-style PNGs (per-robot
position error and trace(P_xy) over time, one file per method) and the Pareto plot into DIR.
Parameter choices are documented in the README's MRCLAM section (sigma_phi was set from this data
set's camera residuals; everything else is a prior choice or calibrated on the advanced robot only).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from evloc_drake.data import mrclam as mc
from evloc_drake.estimation import mrclam_replay as rp


def pareto(points):
    """Indices of the non-dominated (messages, rmse) points (fewer messages and lower RMSE are better)."""
    idx = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    out, best = [], math.inf
    for i in idx:
        if points[i][1] < best:
            out.append(i)
            best = points[i][1]
    return out


def plot_run(res, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    for i, r in enumerate(res.robots):
        e = res.position_errors()[:, i]
        v = res.valid[:, i]
        lbl = f"R{r}" + (" (advanced)" if r in res.config.advanced else "") + f"  RMSE {res.rmse(r):.3f} m"
        ax[0].plot(res.t[v], e[v], lw=0.8, label=lbl)
        ax[1].semilogy(res.t, res.P[:, i, 0, 0] + res.P[:, i, 1, 1], lw=0.8, label=f"R{r}")
    ax[0].set_ylabel("position error [m]")
    ax[0].legend(fontsize=8, ncol=3)
    ax[0].set_title(f"MRCLAM {res.config.label()}: group RMSE {res.group_rmse():.3f} m, "
                    f"{res.messages()} messages, NEES {res.nees_position():.2f}")
    ax[1].set_ylabel("trace P_xy [m^2]")
    ax[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_pareto(rows, tc, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    M, E = tc.messages(), tc.group_rmse()
    for fusion, mk in (("kf", "o-"), ("ci", "s--")):
        pts = sorted((r.messages() / M * 100, r.group_rmse(), r.config.ra_lim) for r in rows
                     if r.config.method == "ecla" and r.config.fusion == fusion and r.config.ecla_model == "batch")
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], mk, label=f"ECLA{'-CI' if fusion == 'ci' else ''}")
            for p in pts:
                ax.annotate(f"{p[2]:g}", (p[0], p[1]), fontsize=7)
    ax.axvline(10, color="g", lw=0.8, ls=":")
    ax.axhline(1.5 * E, color="g", lw=0.8, ls=":", label="target: 10 % msgs, 1.5x TCLA")
    ax.plot([100], [E], "k*", ms=10, label="TCLA")
    ax.set_xscale("log")
    ax.set_xlabel("messages [% of TCLA]")
    ax.set_ylabel("RMSE non-advanced [m]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def load_data(path=None):
    """The data set at ``path`` (default: found in shared/data), or None with a message on stderr."""
    path = path or mc.find_data_dir()
    if path is None:
        print("MRCLAM_Dataset6 not found: pass --data or set EVLOC_DATA", file=sys.stderr)
        return None
    return mc.load_mrclam(path)


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="MRCLAM_DatasetN directory (default: find shared/data)")
    ap.add_argument("--advanced", default="1", help="comma-separated ids of the advanced robots")
    ap.add_argument("--ra-lims", default="0.5,1,2,4,8,16,32")
    ap.add_argument("--ci-lims", default="2,8", help="R_A,lim values for the covariance-intersection rows")
    ap.add_argument("--push-interval", type=float, default=5.0, help="altruistic push: at most one per neighbour per S")
    ap.add_argument("--no-push", action="store_true", help="ECLA without altruistic pushes")
    ap.add_argument("--best-only", action="store_true", help="fuse only the neighbour with the lowest P_R,p")
    ap.add_argument("--duration", type=float, default=float("inf"))
    ap.add_argument("--gate", type=float, default=20.0)
    ap.add_argument("--global-rate", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-robot", action="store_true", help="print per-robot RMSE and messages")
    ap.add_argument("--out", default=None, help="folder for CoLo-style PNGs (error and trace(P) per robot)")
    ap.add_argument("--landmarks", action="store_true",
                    help="landmark mode (fusion luft only): DR, TCLA, ECLA with landmark range/bearing")
    ap.add_argument("--no-luft", action="store_true", help="without the fusion='luft' rows")
    args = ap.parse_args(argv)

    data = load_data(args.data)
    if data is None:
        return 2
    adv = tuple(int(s) for s in args.advanced.split(",") if s)
    base = rp.ReplayConfig(advanced=adv, duration=args.duration, gate=args.gate, seed=args.seed,
                           global_rate=args.global_rate, best_only=args.best_only,
                           altruistic="off" if args.no_push else "all", altruistic_interval=args.push_interval)
    lims = [float(s) for s in args.ra_lims.split(",") if s]
    ci_lims = [float(s) for s in args.ci_lims.split(",") if s]
    cfgs = rp.standard_configs(base, lims, ci_lims, luft_rows=not args.no_luft)
    if args.landmarks:
        lm = replace(base, fusion="luft", landmarks=True)
        luft_ecla = rp.standard_configs(base, lims, ci_lims, thesis_rows=False)[-1]
        cfgs = [replace(lm, method="dr"), replace(lm, method="tcla"), replace(luft_ecla, landmarks=True)]
    t_all = time.time()
    rows = []
    for c in cfgs:
        t = time.time()
        rows.append((rp.replay(data, c), time.time() - t))
    res = [r for r, _ in rows]
    robots = res[0].robots
    others = [i for i in robots if i not in adv]
    dr, tc = res[0], res[1]
    dr_rmse, tc_rmse, tc_msgs = dr.group_rmse(), tc.group_rmse(), tc.messages()
    dr_per, dr_pool = mc.dead_reckoning_rmse(data, robots=others)
    print(f"MRCLAM {data.path.name}: advanced robot(s) {adv}; replay {res[0].t[0]:.1f}-{res[0].t[-1]:.1f} s "
          f"after the first Vicon stamp; RMSE pooled over robots {others} at the Vicon stamps; messages = "
          f"sent + received over all robots; NEES = mean 2-D position NEES (2 if consistent)")
    print(f"dead reckoning outside the grid (exact arcs from Vicon at the first odometry time): pooled "
          f"{dr_pool:.3f} m, mean of robots {np.mean(list(dr_per.values())):.3f} m "
          f"({', '.join(f'R{k} {v:.2f}' for k, v in dr_per.items())})")
    per_hdr = (" " + " ".join(f"{'R' + str(i):>6s}" for i in robots) + " " +
               " ".join(f"{'m' + str(i):>5s}" for i in robots)) if args.per_robot else ""
    hdr = f"{'method':30s} {'RMSE':>6s} {'xDR':>5s} {'msgs':>6s} {'%TCLA':>6s} {'bytes':>7s} {'NEES':>6s} " \
          f"{'upd':>5s}{per_hdr} {'s':>4s}"
    print(hdr)
    print("-" * len(hdr))
    for r, el in rows:
        g = r.group_rmse()
        pct = 100.0 * r.messages() / tc_msgs if tc_msgs else float("nan")
        per = (" " + " ".join(f"{r.rmse(i):6.3f}" for i in robots) + " " +
               " ".join(f"{r.messages(i):5d}" for i in robots)) if args.per_robot else ""
        print(f"{r.config.label():30s} {g:6.3f} {dr_rmse / g:5.1f} {r.messages():6d} {pct:6.2f} "
              f"{r.log.total_bytes:7d} {r.nees_position():6.2f} {sum(r.updates.values()):5d}{per} {el:4.1f}")
    ecla = [r for r in res if r.config.method == "ecla" and r.config.fusion == "kf" and r.config.ecla_model == "batch"]
    if not args.landmarks:                  # the thesis-form (kf) targets
        front = pareto([(r.messages(), r.group_rmse()) for r in ecla])
        print("Pareto front (ECLA, messages vs RMSE): " + "; ".join(
            f"R_A,lim={ecla[i].config.ra_lim:g}: {100 * ecla[i].messages() / tc_msgs:.1f} % / {ecla[i].group_rmse():.3f} m"
            for i in front))
        print(f"target 1 (TCLA and ECLA cut DR's RMSE >= 5x): TCLA {dr_rmse / tc_rmse:.1f}x "
              f"{'met' if dr_rmse / tc_rmse >= 5 else 'NOT met'}")
        ok = [r for r in ecla if r.messages() <= 0.1 * tc_msgs]
        if ok:
            best = min(ok, key=lambda r: r.group_rmse())
            b = best.group_rmse()
            print(f"target 2 (ECLA <= 10 % of TCLA's messages with RMSE <= 1.5x TCLA's): best {best.config.label()} "
                  f"RMSE {b:.3f} m = {b / tc_rmse:.2f}x TCLA, {100 * best.messages() / tc_msgs:.1f} % of TCLA's messages, "
                  f"{dr_rmse / b:.1f}x better than DR -> {'met' if b <= 1.5 * tc_rmse and dr_rmse / b >= 5 else 'NOT met'}")
        else:
            print("target 2: no ECLA row within 10 % of TCLA's messages -> NOT met")
    luft = {r.config.method: r for r in res if r.config.fusion == "luft"}
    if "tcla" in luft and "ecla" in luft:
        lt, le = luft["tcla"], luft["ecla"]
        frac, ratio = le.messages() / tc_msgs, le.group_rmse() / tc_rmse
        print(f"issue 11 (fusion luft): TCLA-luft RMSE {lt.group_rmse():.3f} m = {lt.group_rmse() / tc_rmse:.2f}x "
              f"TCLA's, NEES {lt.nees_position():.2f}; ECLA-luft {100 * frac:.1f} % of TCLA's messages at "
              f"{ratio:.2f}x TCLA's RMSE, NEES {le.nees_position():.2f} -> messages/RMSE "
              f"{'met' if frac <= 0.1 and ratio <= 1.3 else 'NOT met'}, NEES <= 3 "
              f"{'met' if max(lt.nees_position(), le.nees_position()) <= 3 else 'NOT met'}")
    if args.landmarks and "tcla" in luft and "ecla" in luft:
        lt, le = luft["tcla"], luft["ecla"]
        ok = lt.group_rmse() <= 0.17 and max(lt.nees_position(), le.nees_position()) <= 3.0
        print(f"issue 11 (landmarks, advanced {adv or 'none'}): TCLA RMSE {lt.group_rmse():.3f} m (goal <= 0.17, "
              f"CoLo-AT LS-BDA 0.179), NEES TCLA {lt.nees_position():.2f} ECLA {le.nees_position():.2f} (goal <= 3); "
              f"ECLA {le.group_rmse():.3f} m at {100 * le.messages() / lt.messages():.1f} % of TCLA's messages; "
              f"landmark outliers refused {lt.refused.get('gated_landmark', 0)} / {le.refused.get('gated_landmark', 0)}"
              f" -> {'met' if ok else 'NOT met'}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for r in res:
            name = r.config.label().replace(" ", "_").replace(",", "").replace("=", "")
            plot_run(r, out / f"mrclam_{name}.png")
        plot_pareto(res, tc, out / "mrclam_pareto.png")
        print(f"plots written to {out}")
    print(f"total {time.time() - t_all:.1f} s")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
