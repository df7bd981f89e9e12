"""MRCLAM dataset replay: dead reckoning vs TCLA vs ECLA (several R_A,lim) vs ECLA with covariance
intersection.  Prints a table (method, position RMSE per robot, pooled RMSE of the non-advanced robots,
messages = sent + received summed over robots, bytes on the medium, mean 2-D position NEES) and the
command that produced it.

    /work/venv/bin/python benchmarks/mrclam_eval.py [--data DIR] [--advanced 1] [--ra-lims 2,4,8]
        [--model rb|pose] [--duration S] [--gate G]
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import replace

from evloc_drake.data import mrclam as mc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="MRCLAM_DatasetN directory (default: find shared/data)")
    ap.add_argument("--advanced", default="1", help="comma-separated ids of the advanced robots")
    ap.add_argument("--ra-lims", default="1,2,4,8,16")
    ap.add_argument("--model", default="rb", choices=["rb", "pose"], help="ECLA relative update form")
    ap.add_argument("--all-neighbours", action="store_true", default=True)
    ap.add_argument("--best-only", dest="all_neighbours", action="store_false")
    ap.add_argument("--duration", type=float, default=float("inf"))
    ap.add_argument("--gate", type=float, default=20.0)
    ap.add_argument("--global-rate", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    path = args.data or mc.find_data_dir()
    if path is None:
        print("MRCLAM_Dataset6 not found: pass --data or set EVLOC_DATA", file=sys.stderr)
        return 2
    data = mc.load_mrclam(path)
    adv = tuple(int(s) for s in args.advanced.split(",") if s)
    base = mc.ReplayConfig(advanced=adv, duration=args.duration, gate=args.gate, seed=args.seed,
                           global_rate=args.global_rate, ecla_model=args.model,
                           best_only=not args.all_neighbours)
    lims = [float(s) for s in args.ra_lims.split(",") if s]
    cfgs = mc.standard_configs(base, lims)
    rows = []
    t_all = time.time()
    for c in cfgs:
        t = time.time()
        r = mc.replay(data, c)
        rows.append((r, time.time() - t))
    others = [i for i in rows[0][0].robots if i not in adv]
    hdr = f"{'method':26s} " + " ".join(f"{'R' + str(i):>6s}" for i in rows[0][0].robots) + \
        f" {'RMSE*':>6s} {'xDR':>5s} {'msgs':>7s} {'%TCLA':>6s} {'bytes':>8s} {'NEES':>7s} {'upd':>5s} {'s':>4s}"
    dr_rmse = rows[0][0].group_rmse()
    tc_msgs = rows[1][0].messages()
    print(f"MRCLAM {data.path.name}: advanced robot(s) {adv}; RMSE* pooled over robots {others}; "
          f"messages = sent + received over all robots; NEES = mean 2-D position NEES (2 if consistent)")
    print(hdr)
    print("-" * len(hdr))
    for r, el in rows:
        per = " ".join(f"{r.rmse(i):6.3f}" for i in r.robots)
        g = r.group_rmse()
        pct = 100.0 * r.messages() / tc_msgs if tc_msgs else float("nan")
        print(f"{r.config.label():26s} {per} {g:6.3f} {dr_rmse / g:5.1f} {r.messages():7d} {pct:6.2f} "
              f"{r.log.total_bytes:8d} {r.nees_position():7.2f} {sum(r.updates.values()):5d} {el:4.1f}")
    tc = rows[1][0].group_rmse()
    ok = [(r, el) for r, el in rows[2:] if r.messages() <= 0.1 * tc_msgs]
    if ok:
        best = min(ok, key=lambda x: x[0].group_rmse())[0]
        print(f"best ECLA with <= 10 % of TCLA's messages: {best.config.label()}  RMSE {best.group_rmse():.3f} m "
              f"= {best.group_rmse() / tc:.2f} x TCLA, {100 * best.messages() / tc_msgs:.1f} % of TCLA's messages")
    print(f"total {time.time() - t_all:.1f} s")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
