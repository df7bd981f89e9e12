"""MRCLAM dataset replay as a Drake diagram with network latency and loss (systems/mrclam_replay.py).

For every latency x loss pair, runs TCLA and the best ECLA of benchmarks/mrclam_eval.py (batched, pushes
at most every 5 s, R_A,lim = 8) through :class:`evloc_drake.systems.group.Network` and prints: pooled
position RMSE of the non-advanced robots at the Vicon stamps, improvement over dead reckoning, messages
(sent + received over all robots; a lost message counts as sent only), % of the TCLA run's messages at
the same latency/loss, messages lost, ECLA exchanges given up (reply timeout), mean 2-D position NEES and
wall time.  Reference rows: dead reckoning (exact arcs, as in mrclam_eval) and the synchronous numpy
replay (no latency or loss).  Then whether the issue's targets hold in every condition, and the command.

    python benchmarks/mrclam_network.py [--data DIR] [--latency 0.02,0.1,0.3]
        [--loss 0,0.1,0.3] [--ra-lim 8] [--push-interval 5] [--reply-timeout 1.0] [--duration S] [--seed 0]
        [--retries 2] [--retry-after 0.3] [--retry-backoff 1.5] [--push-if-needed]

``--retries N``: a requester whose reply has not come sends the request again, at most N times per
neighbour, ``--retry-after`` s after the request and then x``--retry-backoff`` (within the reply timeout;
every retry is a message; a retry goes only to a neighbour whose reply would still be fused).  The "done"
column is the fraction of ECLA exchanges that got every reply.  ``--push-if-needed``: no altruistic push
to a robot whose last message reported R_A <= R_A,lim (ReplayConfig.push_if_needed, mrclam_replay.push_unneeded).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import replace

from evloc_drake.data import mrclam as mc
from evloc_drake.estimation import mrclam_replay as rp
from evloc_drake.systems import mrclam_replay as mr
from mrclam_eval import load_data   # benchmarks/ is on sys.path when run as a script


def _floats(s):
    return [float(v) for v in s.split(",") if v]


def main(argv=None):
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="MRCLAM_DatasetN directory (default: find shared/data)")
    ap.add_argument("--latency", default="0.02,0.1,0.3", help="one-way latencies [s]")
    ap.add_argument("--loss", default="0,0.1,0.3", help="loss probabilities")
    ap.add_argument("--jitter", type=float, default=0.0)
    ap.add_argument("--ra-lim", type=float, default=8.0)
    ap.add_argument("--push-interval", type=float, default=5.0)
    ap.add_argument("--reply-timeout", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=float("inf"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--retries", type=int, default=0, help="ECLA retries per neighbour within an exchange")
    ap.add_argument("--retry-after", type=float, default=0.3, help="[s] wait before the first retry")
    ap.add_argument("--retry-backoff", type=float, default=1.5, help="factor on each further wait")
    ap.add_argument("--push-if-needed", action="store_true", help="push only to robots that may need it")
    args = ap.parse_args(argv)

    data = load_data(args.data)
    if data is None:
        return 2
    base = rp.ReplayConfig(duration=args.duration, seed=args.seed, ra_lim=args.ra_lim,
                           altruistic_interval=args.push_interval, retries=args.retries,
                           retry_after=args.retry_after, retry_backoff=args.retry_backoff,
                           push_if_needed=args.push_if_needed)
    configs = {"TCLA": replace(base, method="tcla"), "ECLA": replace(base, method="ecla")}
    others = tuple(r for r in sorted(data.robots) if r not in base.advanced)
    t_all = time.time()
    rows = []          # (latency, loss, name, result, seconds)
    for name, cfg in configs.items():
        t = time.time()
        rows.append(("sync", "-", name, rp.replay(data, cfg), time.time() - t))
    for lat in _floats(args.latency):
        for loss in _floats(args.loss):
            net = mr.NetworkConfig(latency=lat, loss=loss, jitter=args.jitter, reply_timeout=args.reply_timeout)
            for name, cfg in configs.items():
                t = time.time()
                rows.append((lat, loss, name, mr.run_mrclam_diagram(data, cfg, net), time.time() - t))
    r0 = rows[0][3]
    _, dr = mc.dead_reckoning_rmse(data, robots=others, t_end=None if args.duration == float("inf") else r0.t[-1])
    print(f"MRCLAM {data.path.name}: replay {r0.t[0]:.1f}-{r0.t[-1]:.1f} s after the first Vicon stamp "
          f"({len(r0.t)} steps of {base.Ts} s); advanced robot(s) {base.advanced}; RMSE pooled over robots "
          f"{others}; ECLA R_A,lim = {args.ra_lim:g}, pushes every {args.push_interval:g} s; reply timeout "
          f"{args.reply_timeout:g} s; retries {args.retries} (after {args.retry_after:g} s, x{args.retry_backoff:g}); "
          f"jitter {args.jitter:g} s; seed {args.seed}")
    hdr = (f"{'latency':>7s} {'loss':>4s} {'method':6s} {'RMSE':>6s} {'xDR':>5s} {'msgs':>6s} {'%TCLA':>6s} "
           f"{'lost':>5s} {'t/o':>4s} {'retry':>5s} {'done':>5s} {'NEES':>6s} {'wall s':>6s}")
    print(hdr)
    print("-" * len(hdr))
    print(f"{'-':>7s} {'-':>4s} {'DR':6s} {dr:6.3f} {1.0:5.1f} {0:6d} {'':>6s} {0:5d} {0:4d} {'':>5s} {'':>5s} "
          f"{'':>6s} {'':>6s}")
    tcla_msgs = {(lat, loss): r.messages() for (lat, loss, name, r, _) in rows if name == "TCLA"}
    verdicts = []
    for (lat, loss, name, r, el) in rows:
        g = r.group_rmse()
        m = r.messages()
        pct = 100.0 * m / tcla_msgs[(lat, loss)]
        lat_s = lat if isinstance(lat, str) else f"{lat:g}"
        loss_s = loss if isinstance(loss, str) else f"{loss:g}"
        ex = r.exchanges
        done = f"{ex['complete'] / ex['opened']:5.2f}" if ex.get("opened") else ""
        print(f"{lat_s:>7s} {loss_s:>4s} {name:6s} {g:6.3f} {dr / g:5.1f} {m:6d} {pct:6.2f} {r.log.lost:5d} "
              f"{r.refused.get('reply_timeout', 0):4d} {ex.get('retried', 0):5d} {done:>5s} {r.nees_position():6.2f} "
              f"{el:6.1f}")
        if name == "ECLA":
            tc = next(x[3] for x in rows if x[0] == lat and x[1] == loss and x[2] == "TCLA")
            gt = tc.group_rmse()
            ok = dr / gt >= 5 and dr / g >= 5 and m <= 0.10 * tc.messages() and g <= 1.5 * gt
            verdicts.append((lat_s, loss_s, dr / gt, dr / g, pct, g / gt, ok))
    print("targets (TCLA and ECLA cut DR's RMSE >= 5x; ECLA <= 10 % of TCLA's messages with RMSE <= 1.5x TCLA's):")
    for (lat_s, loss_s, xt, xe, pct, ratio, ok) in verdicts:
        print(f"  latency {lat_s:>4s} loss {loss_s:>3s}: TCLA {xt:4.1f}x, ECLA {xe:4.1f}x DR, ECLA {pct:5.1f} % of "
              f"TCLA's messages, {ratio:4.2f}x TCLA's RMSE -> {'met' if ok else 'NOT met'}")
    print(f"total {time.time() - t_all:.1f} s")
    print("command: " + " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
