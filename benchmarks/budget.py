"""The budget trigger against fixed R_A,lim (issue 13, part 1): queries, RMSE and NEES on the 10-min
differential square and on other paths / speeds, over several seeds, with the Pareto plot (RMSE against
queries).

    python benchmarks/budget.py [--budgets 0.5,1,2,4,8] [--limits ...] [--seeds 1-8] [--duration 600]
        [--conditions square,circle,double_square,fast] [--jobs 1] [--out out/budget] [--reuse]
        [--parts fixed,budget,report] [--also CACHE,...] [--baseline CACHE]
    python benchmarks/budget.py --group 20,40,60 [--group-limits 0.5,2,8,32] [--group-duration S]
    python benchmarks/budget.py --coop 20,30,40 [--coop-limits 3.73,11.2,22.4] [--coop-duration 1200]
    python benchmarks/budget.py --diagnose circle:1,double_square:4,fast:4 [--seeds 1-8] [--limits ...]

For each condition it runs the base scenario of ``diagrams/differential_square_30min.yaml`` (KF EBGC,
KF2s4m with the simplified correction) with ``trigger.kind=budget`` at each budget B, and with the fixed
ellipse trigger at each R_A,lim (a factor sqrt(2) apart), each for every seed. One run's RMSE is a
lottery (the few camera fixes a run takes, where on the path they land, and the odometry noise between
them: 0.03-0.10 m at one limit), so every figure is over the seeds: queries are the mean, the RMSE is
pooled (sqrt of the mean of the runs' MSE).

"best fixed" is the fixed-limit curve on the same seeds (per limit: mean queries, pooled RMSE), fitted
monotone (isotonic: log RMSE non-increasing in log queries) and read linearly in log-log at the budget
runs' mean queries; the ratio is budget RMSE / that (issue target <= 1.1). Its uncertainty is a paired
bootstrap over seeds (each resample recomputes the budget's pooled RMSE and the fixed fit from the same
resampled seeds): "+-" is the standard error, "90 %" the percentile interval, "holds" / "fails" say the
interval is on one side of 1.1 and "holds?" / "fails?" that it straddles it. "gate shut %" is the share of the run the request gates were closed (the thesis's abrupt-motion inhibit
holds every request while the wheels' PID error exceeds 2 rad/s, and 1 s after: the corners and the transients
after each correction, 19-33 % of the run at 0.17-0.28 m/s; with a fixed look-ahead, ``navigation.lookahead_time=0``,
the robot weaves above about 0.17 m/s and the gate is shut most of the run). "max 60 s" is the most
queries in any closed 60 s window over all seeds (request times from the replies: t_reply - T_ss). The
last table runs, on every other condition and the first seed, the fixed R_A,lim that meets 10 B queries
on the square (interpolated from the square's sweep): one fixed limit does not meet the budget elsewhere.

``--parts ...,direct`` runs, per cell (``--direct-cells COND:B,...``, default all), the fixed limit
interpolated (log-log, over the sweep's mean counts) to the budget's query count on the same seeds, and
prints the budget's RMSE over it: the fit is monotone by construction, and where the curve is rough (on
the circle the 12-query limit is 1.05 laps apart, a lucky phase) it promises an RMSE that no fixed limit
with the budget's count reaches, or misses one that it does. A summary line gives both readings over the
cells, the fit's geometric mean over the direct runs and the spread, and the cells where the direct fixed
limit breaks the budget's 60-s window. Each fixed sweep's roughness (rms of log RMSE / monotone fit over
its limits) is printed with it.

``--conditions speed021`` (the square at 0.21 m/s, the thesis's gates on) was held out of the turn guard's
design: its fixed sweep and budget runs were first run after the guard was fixed. ``rectangle``,
``lemniscate``, ``slow`` (the square at 0.10 m/s) and ``speed017`` were added after the controller was final and were
never tuned on. ``square_default`` and
``fast_default`` are the square at 0.14 and 0.28 m/s with ``profile=default`` (the Kalman correction): a
review of the guard off the thesis profile it was designed on.

``--budget-set trigger.decreasing_step=true,trigger.late_band=0.5`` runs the budget trigger with the
controller's options (estimation/budget.py; give it its own ``--out``); ``--budget-set
trigger.turn_guard=false`` runs it without its default turn guard, ``--budget-set trigger.start_due=false``
with the first query at the configured limit (the controller before the due start).

Runs are cached in OUT/results.json with the budget config's defaults and the git revision (``--reuse``
re-uses the runs it holds and adds the missing ones, if both match; else it says so in one line, keeps the old
cache as OUT/results.stale-REV.json and redoes them; the revision is the last commit, and any uncommitted edit, of
evloc_drake/, benchmarks/, diagrams/ and pyproject.toml, so a README edit keeps a cache);
``--parts fixed`` / ``--parts budget`` run one half (e.g. in two processes with two ``--out``), ``--also``
reads more caches, and ``--baseline CACHE`` compares these budget runs with another controller's, paired by
seed. The Pareto plot is OUT/budget_pareto.png.

``--diagnose COND:B,...`` compares, per cell and seed, the budget run with the two fixed limits whose
query counts bracket it (from the cache of ``--reuse`` / ``--also`` if there, else the sweep is run):
where the budget loses (the squared error of the first 120 s against the rest: a start transient), how
its limit moves (the first query's time and limit, the spread of log R_A,lim at the queries after the
first three: an oscillation, the share of queries fired overdue, the queries the turn guard held), and where the fixes land (the
interval's coefficient of variation; fixes setting the heading more than 5 deg off, i.e. captured in a
turn, since the simplified correction takes the camera's heading).

``--group`` replays MRCLAM 6 (batched ECLA with pushes, robot 1 advanced) with the group budget
``ReplayConfig.message_budget_per_min`` at each budget and with fixed R_A,lim beside it: messages per
minute (every cooperative message, counted once when sent), the fewest in a 60 s window (1-s grid) and
the most in any closed 60 s window (exact),
the group RMSE and NEES.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from evloc_drake.estimation.budget import most_in_window
from evloc_drake.scenarios.builder import run_scenario
from evloc_drake.scenarios.config import apply_overrides, load_experiment
from evloc_drake.scenarios.parallel import run_all
from evloc_drake.systems.ports import REPLY

DIAGRAM = Path(__file__).resolve().parents[1] / "diagrams" / "differential_square_30min.yaml"
CONDITIONS = {
    "square": [],
    "circle": ["navigation.path=circle"],
    "double_square": ["navigation.path=double_square"],
    # the square at 0.28 m/s, the thesis's gates on (the look-ahead scales with speed, so the robot does not
    # weave and the abrupt-motion gate opens on the straights)
    "fast": ["navigation.speed=0.28"],
    # the square with the filter's process noise Q x 4 (a differently tuned filter): R_A grows faster
    "q4": ["filter.q_scale=4"],
    # held out (not used while the turn guard was designed): the square at 0.21 m/s, the thesis's gates on
    "speed021": ["navigation.speed=0.21"],
    # held out (added after the controller was final, never tuned on): two more paths and a slower speed
    "rectangle": ["navigation.path=rectangle"],
    "lemniscate": ["navigation.path=lemniscate"],
    "slow": ["navigation.speed=0.10"],
    "speed017": ["navigation.speed=0.17"],
    # review only: the default profile (the Kalman correction, not the thesis's simplified one) on the square
    # at 0.14 and 0.28 m/s, where the turn guard was not designed
    "square_default": ["profile=default"],
    "fast_default": ["profile=default", "navigation.speed=0.28"],
}
BUDGETS = [0.5, 1.0, 2.0, 4.0, 8.0]
LIMITS = [2.0 ** (k / 2) for k in range(-7, 5)]          # 0.088 ... 4, a factor sqrt(2) apart
SEEDS = list(range(1, 9))
DEFAULT_CONDITIONS = ["square", "circle", "double_square", "fast"]      # the issue's; q4 on request


def request_times(r):
    """Times of the link's requests: t_reply - T_ss at the first sample of each delivered reply."""
    seq = r.replies[:, REPLY.seq]
    first = np.r_[0, np.nonzero(np.diff(seq) > 0)[0] + 1]
    first = first[seq[first] > 0]
    return r.replies[first, REPLY.t_reply] - r.replies[first, REPLY.T_ss]


def counts_in_windows(sent, t_start, t_end, window=60.0, step=1.0):
    """Messages in every ``window``-s window of [t_start, t_end], slid over a ``step``-s grid (from
    t_start + window); ``sent`` sorted."""
    ends = np.arange(t_start + window, t_end + 1e-9, step)
    return np.searchsorted(sent, ends, side="right") - np.searchsorted(sent, ends - window, side="right")


#: what a run's result depends on in the tree (a commit or edit elsewhere, e.g. the README, keeps a cache valid)
RUN_SOURCES = ("evloc_drake", "benchmarks", "diagrams", "pyproject.toml")


def cache_meta():
    """What a cache's runs depend on beyond their overrides: the budget config's defaults (the controller's
    options) and the run sources' revision: the last commit that changed :data:`RUN_SOURCES`, plus
    ``-dirty-<hash of their uncommitted diff>`` (left out without git)."""
    import hashlib
    import subprocess
    from dataclasses import asdict
    from evloc_drake.systems.budget_trigger import BudgetEvent
    meta = {"budget_defaults": asdict(BudgetEvent())}
    root = str(Path(__file__).resolve().parents[1])

    def git(*args):
        return subprocess.run(["git", "-C", root, *args, "--", *RUN_SOURCES], capture_output=True, timeout=10)
    try:
        rev = git("log", "-1", "--format=%H")
        diff = git("diff", "--no-ext-diff", "--no-textconv", "--binary", "HEAD")
        new = git("ls-files", "-z", "--others", "--exclude-standard")
        if rev.returncode == 0 and rev.stdout.strip() and diff.returncode == 0 and new.returncode == 0:
            h = hashlib.sha1(diff.stdout)
            for name in sorted(n for n in new.stdout.decode().split("\0") if n):   # untracked sources count too
                h.update(name.encode())
                try:
                    h.update((Path(root) / name).read_bytes())
                except OSError:
                    pass
            dirty = bool(diff.stdout.strip() or new.stdout.strip())
            meta["git"] = rev.stdout.decode().strip()[:12] + (f"-dirty-{h.hexdigest()[:8]}" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return meta


def meta_mismatch(cached: dict, meta: dict):
    """The first field of ``meta`` that the cache ``cached`` records otherwise (or does not record), or None."""
    old = cached.get(META_KEY)
    if not isinstance(old, dict):
        return "no recorded defaults or revision"
    for name in list(meta) + [k for k in old if k not in meta]:
        value = meta.get(name)
        if old.get(name) != value:
            return f"{name} {old.get(name)!r} (now {value!r})" if name == "git" else f"other {name}"
    return None


META_KEY = "_meta"


def run(job):
    """One 600-s run: ``job = (duration, overrides)`` -> its summary (a picklable top-level function)."""
    duration, overrides = job
    base = apply_overrides(load_experiment(DIAGRAM).scenario, [f"duration={duration:g}"])
    r = run_scenario(apply_overrides(base, overrides))
    m = r.metrics
    return {"set": overrides, "queries": m.global_queries, "rmse": m.rmse, "nees": m.mean_nees,
            "max60": most_in_window(request_times(r)), "wall": r.wall_time,
            "gate_closed": sum(closed for closed, _ in r.gates.values()) / duration}


def gate_share(runs):
    """Mean share of the run (%) the request gates (the abrupt-motion inhibit, the GPS gate) were closed,
    over the runs; "-" for runs cached before it was recorded."""
    shares = [r.get("gate_closed") for r in runs]
    return "-" if None in shares else f"{100 * float(np.mean(shares)):.0f}"


def pooled(runs):
    """(mean queries, pooled RMSE, mean NEES, worst window) of one setting's runs over the seeds."""
    return (float(np.mean([r["queries"] for r in runs])), float(np.sqrt(np.mean([r["rmse"] ** 2 for r in runs]))),
            float(np.mean([r["nees"] for r in runs])), max(r["max60"] for r in runs))


def interp_loglog(x, xs, ys):
    """Linear interpolation of log y against log x between neighbours (NaN outside the range)."""
    pts = sorted((a, b) for a, b in zip(xs, ys) if a > 0 and b > 0)
    if not pts or x <= 0 or not pts[0][0] <= x <= pts[-1][0]:
        return float("nan")
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    # equal query counts at different limits: keep the lowest RMSE at each count
    ux = np.unique(lx)
    uy = np.array([ly[lx == u].min() for u in ux])
    return float(np.exp(np.interp(math.log(x), ux, uy)))


def fmt_table(header, rows):
    if not rows:
        return "  ".join(str(h) for h in header) + "\n(no rows)"
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(str(c).rjust(w) for c, w in zip(cells, widths))
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def parse_seeds(text):
    """``1-6`` or ``1,2,5``."""
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def isotonic_decreasing(x, y, w=None):
    """The least-squares fit of ``y`` non-increasing in ``x`` (pool-adjacent-violators): the fitted values,
    in the order of ``x`` given. Ties in ``x`` are pooled."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    w = np.ones_like(y) if w is None else np.asarray(w, float)
    order = np.argsort(x, kind="stable")
    blocks = []                                  # [mean, weight, count, first x, last x] of each block
    for k in order:
        blocks.append([y[k], w[k], 1, x[k], x[k]])
        while len(blocks) > 1 and (blocks[-2][0] < blocks[-1][0] or blocks[-2][4] == blocks[-1][3]):
            b = blocks.pop()
            a = blocks[-1]
            a[0] = (a[0] * a[1] + b[0] * b[1]) / (a[1] + b[1])
            a[1] += b[1]
            a[2] += b[2]
            a[4] = b[4]
    fit = np.concatenate([[m] * n for m, _, n, _, _ in blocks])
    out = np.empty_like(fit)
    out[order] = fit
    return out


def monotone_curve(qs, rmses):
    """The fixed-limit curve as a monotone fit: log RMSE non-increasing in log queries (isotonic, each
    limit one point), then linear between the fitted points in log-log. Returns ``f(q)`` (NaN outside the
    queries of the sweep)."""
    pts = [(q, r) for q, r in zip(qs, rmses) if q > 0 and r > 0]
    if not pts:                                   # no fixed limit sent a query (e.g. a very short run)
        return lambda q: float("nan")
    lq = np.log([p[0] for p in pts])
    fit = isotonic_decreasing(lq, np.log([p[1] for p in pts]))
    ux = np.unique(lq)
    uy = np.array([fit[lq == u][0] for u in ux])
    def f(q):
        if not (q > 0 and math.isfinite(q)) or not ux[0] - 1e-12 <= math.log(q) <= ux[-1] + 1e-12:
            return float("nan")
        return float(np.exp(np.interp(math.log(q), ux, uy)))
    return f


def paired_ratio(budget_runs, fixed_runs, n_boot=2000, seed=0):
    """The budget runs' pooled RMSE over the monotone fixed curve at their mean queries, on the same seeds.

    ``budget_runs``: one run dict per seed; ``fixed_runs``: ``{limit: [run per seed]}``, the same seeds in
    the same order. The uncertainty is a paired bootstrap over seeds: each resample draws seeds with
    replacement and recomputes both the budget's pooled RMSE and the fixed curve from those seeds.
    Returns ``(ratio, best fixed RMSE, SE of the ratio, (5 %, 95 %) percentiles)``."""
    n = len(budget_runs)
    bq = np.array([r["queries"] for r in budget_runs], float)
    bm = np.array([r["rmse"] ** 2 for r in budget_runs])
    fq = np.array([[r["queries"] for r in runs] for runs in fixed_runs.values()], float)
    fm = np.array([[r["rmse"] ** 2 for r in runs] for runs in fixed_runs.values()])

    def at(idx):
        curve = monotone_curve(fq[:, idx].mean(axis=1), np.sqrt(fm[:, idx].mean(axis=1)))
        best = curve(bq[idx].mean())
        return math.sqrt(bm[idx].mean()) / best, best

    ratio, best = at(np.arange(n))
    rng = np.random.default_rng(seed)
    boot = np.array([at(rng.integers(0, n, n))[0] for _ in range(n_boot)]) if n > 1 else np.array([])
    boot = boot[np.isfinite(boot)]
    se = float(boot.std(ddof=1)) if boot.size > 1 else float("nan")
    lo, hi = (np.percentile(boot, [5, 95]) if boot.size > 1 else (math.nan, math.nan))
    return ratio, best, se, (float(lo), float(hi))


def paired_change(new_runs, old_runs, n_boot=2000, seed=0):
    """Pooled RMSE of ``new_runs`` over that of ``old_runs`` (the same seeds, in order), with the SE of a
    paired bootstrap over seeds."""
    a = np.array([r["rmse"] ** 2 for r in new_runs])
    b = np.array([r["rmse"] ** 2 for r in old_runs])
    ratio = math.sqrt(a.mean() / b.mean())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n_boot, len(a)))
    boot = np.sqrt(a[idx].mean(axis=1) / b[idx].mean(axis=1))
    return ratio, float(boot.std(ddof=1))


def verdict(ratio, lo, hi, goal=1.1):
    """``holds`` / ``fails`` when the 90 % interval is on one side of the goal, else ``holds?`` / ``fails?``
    by the point estimate."""
    if hi <= goal:
        return "holds"
    if lo > goal:
        return "fails"
    return "holds?" if ratio <= goal else "fails?"


def budget_and_fixed_jobs(duration, budgets: str, limits: str, start_limit: float):
    """``(duration, budget or None, R_A,lim)`` jobs: each budget of the comma list ``budgets`` (from
    ``start_limit``), then each fixed limit of ``limits``."""
    return ([(duration, float(b), start_limit) for b in budgets.split(",")]
            + [(duration, None, float(v)) for v in limits.split(",") if v])


def traced_run(duration, overrides):
    """One run with the trajectories the diagnosis needs: error and heading error over time, request and
    correction times, and, for a budget run, the trigger's (t, R_A, R_A,lim, mu, tokens) at each update
    (recorded by wrapping the budget trigger's update; the benchmark's own process only)."""
    from evloc_drake.analysis.metrics import position_errors
    from evloc_drake.estimation.budget import BUDGET_STATE
    from evloc_drake.systems import budget_trigger as bt
    trace = []
    update = bt.BudgetTrigger._update

    def recording(self, context, discrete_state):
        _, lim, s = self._step(context)
        trace.append((context.get_time(), self._ra(context), lim, s[BUDGET_STATE.mu], s[BUDGET_STATE.tokens],
                      s[BUDGET_STATE.deferred]))
        update(self, context, discrete_state)
    bt.BudgetTrigger._update = recording
    try:
        base = apply_overrides(load_experiment(DIAGRAM).scenario, [f"duration={duration:g}"])
        r = run_scenario(apply_overrides(base, overrides))
    finally:
        bt.BudgetTrigger._update = update
    heading = np.angle(np.exp(1j * (r.estimate[:, 2] - r.truth[:, 2])))
    return {"t": r.t, "e": position_errors(r.truth[:, :3], r.estimate[:, :3]), "heading": heading,
            "fixes": r.event_times(), "queries": r.metrics.global_queries, "rmse": r.metrics.rmse,
            "trace": np.array(trace) if trace else None}


def diagnosis_row(name, d, early=120.0):
    """One line of the diagnosis: queries, RMSE, the first 120 s's share of the squared error, the first
    fix, the intervals' CV, the fixes that set the heading > 5 deg off; for a budget run, its limit."""
    t, e, fixes = d["t"], d["e"], d["fixes"]
    share = float(np.sum(e[t <= early] ** 2) / np.sum(e ** 2))
    gaps = np.diff(fixes)
    after = np.degrees(np.interp(fixes + 0.3, t, d["heading"]))
    row = [name, d["queries"], f"{d['rmse']:.4f}", f"{share:.2f}", f"{fixes[0]:.1f}" if fixes.size else "-",
           f"{gaps.std() / gaps.mean():.2f}" if gaps.size > 1 else "-", int(np.sum(np.abs(after) > 5.0))]
    tr = d["trace"]
    if tr is None:
        return row + ["", "", "", ""]
    lim_at = np.interp(fixes - 0.25, tr[:, 0], tr[:, 2])
    tok_at = np.interp(fixes - 0.25, tr[:, 0], tr[:, 4])
    steady = np.log(lim_at[3:])
    return row + [f"{lim_at[0]:.3f} / {np.median(lim_at):.3f}", f"{steady.std():.2f}" if steady.size > 1 else "-",
                  f"{np.mean(tok_at > B_DUE + 1e-6):.2f}", int(tr[-1, 5])]


B_DUE = 0.5          # tokens at which a budget query is due (estimation.budget.B_REF)


def diagnose_main(ns, res):
    """``--diagnose``: per cell and seed, the budget run against the two fixed limits that bracket its
    count: the limits from the highest down (counts rising) until one sends at least as many queries,
    each count from the cache ``res`` where it holds the run."""
    header = ["run", "queries", "RMSE", "share <120 s", "first fix", "CV gaps", "fixes > 5 deg",
              "lim first / median", "sd log lim", "overdue", "held in turns"]
    limits = sorted(_numbers("--limits", ns.limits), reverse=True)
    for c, b in parse_cells(ns.diagnose):
        for s in parse_seeds(ns.seeds):
            budget = traced_run(ns.duration, CONDITIONS[c] + ["trigger.kind=budget", f"trigger.budget_per_min={b:g}",
                                                              f"seed={s}"] + [v for v in ns.budget_set.split(",") if v])
            below = above = None
            for v in limits:
                key = f"{c}|fixed|{v:g}|{s}"
                q = res[key]["queries"] if key in res else None
                if q is None:
                    d = traced_run(ns.duration, CONDITIONS[c] + [f"trigger.ra_lim={v:.6g}", f"seed={s}"])
                    q = d["queries"]
                if q <= budget["queries"]:
                    below = v
                if q >= budget["queries"]:
                    above = v
                    break
            rows = [diagnosis_row(f"budget {b:g}", budget)]
            for v in sorted({x for x in (below, above) if x is not None}):
                d = traced_run(ns.duration, CONDITIONS[c] + [f"trigger.ra_lim={v:.6g}", f"seed={s}"])
                rows.append(diagnosis_row(f"fixed {v:.3g}", d))
            print(f"\n{c} B = {b:g}, seed {s} (python benchmarks/budget.py --diagnose {c}:{b:g} --seeds {s}):")
            print(fmt_table(header, rows), flush=True)
    return 0


def group_run(job):
    """One MRCLAM 6 replay: ``job = (duration, budget or None, fixed R_A,lim)`` -> its summary."""
    from evloc_drake.data import mrclam as mc
    from evloc_drake.estimation import mrclam_replay as rp
    duration, budget, lim = job
    data = mc.load_mrclam(mc.find_data_dir())
    cfg = rp.ReplayConfig(advanced=(1,), duration=duration, keep_log=True, ra_lim=lim,
                          message_budget_per_min=budget or 0.0)
    r = rp.replay(data, cfg)
    span = float(r.t[-1] - r.t[0])
    sent = np.array(sorted(e.t for e in r.log.entries if e.direction == "tx"))
    in_window = counts_in_windows(sent, r.t[0], r.t[-1])
    return {"label": cfg.label(), "span": span, "sent": int(sent.size), "per_min": 60.0 * sent.size / span,
            "window_min": int(in_window.min()) if in_window.size else 0,
            "window_max": most_in_window(sent),                  # exact: every closed 60-s window
            "rmse": r.group_rmse(), "nees": r.nees_position()}


def group_main(ns):
    """MRCLAM 6, batched ECLA with pushes, advanced robot 1: the group budget at each B against fixed limits."""
    from evloc_drake.data import mrclam as mc
    if mc.find_data_dir() is None:
        print("budget.py: MRCLAM_Dataset6 not found (set EVLOC_DATA or place shared/data beside the repo)",
              file=sys.stderr)
        return 2
    jobs = budget_and_fixed_jobs(ns.group_duration, ns.group, ns.group_limits, 3.0)
    res = run_all(group_run, jobs, jobs=ns.jobs, label=lambda j: f"budget {j[1]}" if j[1] else f"R_A,lim {j[2]}")
    rows = []
    for (_, b, _), r in zip(jobs, res):
        dev = f"{100 * (r['per_min'] / b - 1):+.1f}" if b else ""
        rows.append([r["label"], f"{r['span']:.0f}", r["sent"], f"{r['per_min']:.1f}", dev,
                     f"{r['window_min']}-{r['window_max']}", f"{r['rmse']:.3f}", f"{r['nees']:.2f}"])
    print(f"MRCLAM 6 group budget (python benchmarks/budget.py --group {ns.group} --group-duration "
          f"{ns.group_duration:g}): messages = every cooperative message sent, once")
    print(fmt_table(["method", "span [s]", "messages", "per min", "dev %", "per 60 s (min-max)",
                     "group RMSE [m]", "NEES xy"], rows))
    return 0


COOP5 = Path(__file__).resolve().parents[1] / "diagrams" / "coop5_linear.yaml"


def coop_run(job):
    """One coop5 Drake group diagram run (ECLA): ``job = (duration, budget or None, R_A,lim)``."""
    from evloc_drake.scenarios.coop.config import apply_coop_overrides, load_coop_experiment
    from evloc_drake.scenarios.coop.run import run_coop
    duration, budget, lim = job
    sets = [f"duration={duration:g}", "coop.method=ecla"]
    sets += [f"coop.message_budget_per_min={budget:g}"] if budget else [f"coop.ra_lim={lim:g}"]
    r = run_coop(apply_coop_overrides(load_coop_experiment(COOP5).scenario, sets), keep_entries=True)
    sent = np.sort(r.entries[r.entries[:, 2] == 0, 0])
    in_window = counts_in_windows(sent, 0.0, duration)
    err = np.hypot(*(r.est[..., :2] - r.truth[..., :2]).transpose(2, 0, 1))[:, ~r.advanced]
    return {"sent": int(sent.size), "per_min": 60.0 * sent.size / duration,
            "window": f"{in_window.min()}-{most_in_window(sent)}" if in_window.size else "-",
            "rmse": float(np.sqrt(np.mean(err ** 2))), "wall": r.wall_time}


def coop_main(ns):
    """coop5 (5 robots, R1 advanced, ECLA-KF): the diagram's group budget at each B against fixed limits."""
    jobs = budget_and_fixed_jobs(ns.coop_duration, ns.coop, ns.coop_limits, 0.0)
    res = run_all(coop_run, jobs, jobs=ns.jobs, label=lambda j: f"budget {j[1]:g}" if j[1] else f"R_A,lim {j[2]:g}")
    rows = []
    for (_, b, lim), r in zip(jobs, res):
        rows.append([f"budget {b:g}/min" if b else f"R_A,lim {lim:g}", r["sent"], f"{r['per_min']:.1f}",
                     f"{100 * (r['per_min'] / b - 1):+.1f}" if b else "", r["window"], f"{r['rmse']:.3f}"])
    print(f"coop5 group diagram, ECLA-KF, {ns.coop_duration:g} s (python benchmarks/budget.py --coop {ns.coop} "
          f"--coop-duration {ns.coop_duration:g}): messages = every message sent, once")
    print(fmt_table(["method", "messages", "per min", "dev %", "per 60 s (min-max)", "RMSE [m] (robots 2-5)"], rows))
    return 0


def parse_cells(text):
    """``COND:B,...`` -> [(COND, B)]; ValueError (one line) for a cell without ``:`` or a B not a number."""
    cells = []
    for cell in (x for x in text.split(",") if x):
        c, sep, b = cell.partition(":")
        if not sep:
            raise ValueError(f"cell {cell!r} is not COND:B (e.g. circle:1)")
        try:
            cells.append((c, float(b)))
        except ValueError:
            raise ValueError(f"cell {cell!r}: budget {b!r} is not a number") from None
    return cells


def _numbers(flag, text, positive=True):
    """The comma list of a flag as floats (empty items skipped); ValueError naming the flag."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{flag} {text!r}: expected numbers separated by commas") from None
    bad = [v for v in values if not (math.isfinite(v) and (v > 0 or not positive))]
    if bad:
        raise ValueError(f"{flag} {text!r}: {bad[0]:g} is not a finite number > 0")
    return values


def bad_arguments(ns):
    """The first problem with the command line's numbers, budgets and cells (one line naming the flag), or
    None. Every budget is checked as the runs will set it (``{B:g}``, with ``--budget-set``), by the
    trigger's own configuration check."""
    from evloc_drake.validation import ConfigError
    try:
        budgets = _numbers("--budgets", ns.budgets)
        _numbers("--limits", ns.limits)
        _numbers("--group", ns.group)
        _numbers("--coop", ns.coop)
        _numbers("--group-limits", ns.group_limits)
        _numbers("--coop-limits", ns.coop_limits)
        if not ns.duration > 0:
            raise ValueError(f"--duration {ns.duration:g}: expected seconds > 0")
        try:
            seeds = parse_seeds(ns.seeds)
        except ValueError:
            raise ValueError(f"--seeds {ns.seeds!r}: expected A-B or A,B,...") from None
        if not seeds:
            raise ValueError(f"--seeds {ns.seeds!r} names no seed")
        diagnose = [("--diagnose", c) for c in parse_cells(ns.diagnose)]
        direct = [("--direct-cells", c) for c in parse_cells(ns.direct_cells)]
    except ValueError as e:
        return str(e)
    conds = ns.conditions.split(",")
    for c in conds:
        if c not in CONDITIONS:
            return f"--conditions: unknown condition {c!r}; known: {', '.join(CONDITIONS)}"
    for flag, (c, b) in diagnose + direct:
        if c not in CONDITIONS:
            return f"{flag} {c}:{b:g}: unknown condition {c!r}; known: {', '.join(CONDITIONS)}"
        if flag == "--direct-cells" and (c not in conds or b not in budgets):
            return f"--direct-cells {c}:{b:g}: the cell is not run (--conditions {ns.conditions}, --budgets {ns.budgets})"
    base = load_experiment(DIAGRAM).scenario
    extra = [v for v in ns.budget_set.split(",") if v]
    items = [(f"--budgets {b:g}", b) for b in budgets] + [(f"--diagnose {c}:{b:g}", b) for _, (c, b) in diagnose]
    for what, b in items:
        try:
            apply_overrides(base, ["trigger.kind=budget", f"trigger.budget_per_min={b:g}"] + extra)
        except ConfigError as e:
            return f"{what}{' with --budget-set ' + ns.budget_set if extra else ''}: {e}"
    return None


def build_parser():
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budgets", default=",".join(f"{b:g}" for b in BUDGETS))
    ap.add_argument("--limits", default=",".join(f"{v:.6g}" for v in LIMITS))
    ap.add_argument("--seeds", default=f"{SEEDS[0]}-{SEEDS[-1]}")
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--conditions", default=",".join(DEFAULT_CONDITIONS), help=f"of {','.join(CONDITIONS)}")
    ap.add_argument("--jobs", type=int, default=0, help="processes (0: up to 2)")
    ap.add_argument("--out", default="out/budget")
    ap.add_argument("--reuse", action="store_true", help="reuse the runs cached in OUT/results.json")
    ap.add_argument("--also", default="", help="more results.json caches to read (read-only), comma-separated")
    ap.add_argument("--baseline", default="", help="a results.json whose budget runs (another controller) are "
                                                   "compared with these, paired by seed")
    ap.add_argument("--parts", default="fixed,budget,report,transfer",
                    help="what to run: fixed (the fixed-limit sweep), budget (the budget runs), report, transfer "
                         "(the square's fixed limit on the other conditions), direct (per cell, the fixed limit "
                         "interpolated to the budget's query count, run on the same seeds)")
    ap.add_argument("--direct-cells", default="", help="COND:B,... : the cells the direct part runs (default all)")
    ap.add_argument("--group", default="", help="MRCLAM 6 group budgets, messages per minute (e.g. 20,40,60): "
                                                "run only the group part")
    ap.add_argument("--group-limits", default="0.5,2,8,32", help="fixed R_A,lim rows beside the group budgets")
    ap.add_argument("--group-duration", type=float, default=math.inf)
    ap.add_argument("--coop", default="", help="coop5 diagram group budgets, messages per minute (e.g. 20,30,40): "
                                               "run only the coop part")
    ap.add_argument("--coop-limits", default="3.73,11.2,22.4", help="fixed R_A,lim rows beside the coop budgets")
    ap.add_argument("--coop-duration", type=float, default=1200.0)
    ap.add_argument("--budget-set", default="", help="more overrides for the budget runs, comma-separated (e.g. "
                                                    "trigger.decreasing_step=true,"
                                                    "trigger.late_band=0.5); use its own --out: the cache keys "
                                                    "do not name them")
    ap.add_argument("--diagnose", default="", help="cells COND:B,... : the budget run against the fixed limits "
                                                  "bracketing its queries, per seed (see the module docstring)")
    return ap


def main(argv=None):
    ns = build_parser().parse_args(argv)
    why = bad_arguments(ns)
    if why:
        print(f"budget.py: {why}", file=sys.stderr)
        return 2
    if ns.coop:
        return coop_main(ns)
    if ns.diagnose:
        cached = {}
        for path in [str(Path(ns.out) / "results.json")] + [v for v in ns.also.split(",") if v]:
            if Path(path).exists():
                cached.update(json.loads(Path(path).read_text()))
        return diagnose_main(ns, cached)
    if ns.group:
        return group_main(ns)
    budgets = _numbers("--budgets", ns.budgets)
    limits = _numbers("--limits", ns.limits)
    seeds = parse_seeds(ns.seeds)
    parts = ns.parts.split(",")
    conds = ns.conditions.split(",")
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "results.json"
    res = json.loads(cache.read_text()) if ns.reuse and cache.exists() else {}
    meta = cache_meta()
    why = meta_mismatch(res, meta) if res else None
    if why:
        if {"fixed", "budget", "direct", "transfer"} & set(parts):     # these parts save the cache: keep the old one
            old = res.get(META_KEY)
            old_rev = old.get("git", "unknown") if isinstance(old, dict) else "unknown"
            kept, k = cache.with_name(f"results.stale-{old_rev}.json"), 1
            while kept.exists():
                k += 1
                kept = cache.with_name(f"results.stale-{old_rev}-{k}.json")
            cache.replace(kept)
            print(f"budget.py: --reuse ignores {cache}: made with {why}; its runs are redone (the old cache is "
                  f"kept as {kept})", file=sys.stderr)
        else:
            print(f"budget.py: --reuse ignores {cache}: made with {why}; re-run with --reuse --parts "
                  "fixed,budget,report to redo its runs (the old cache is then kept as results.stale-REV.json)",
                  file=sys.stderr)
        res = {}
    res[META_KEY] = meta
    budget_set = [v for v in ns.budget_set.split(",") if v]
    also_keys = set()                  # runs read from --also caches: used, never saved as this revision's

    def ensure(jobs):
        """Run the (key, overrides) jobs not in the cache, then save it."""
        todo = [(k, o) for k, o in jobs if k not in res]
        chunk = max(1, ns.jobs) * 2                      # saved every few runs: a cut run keeps them
        for i in range(0, len(todo), chunk):
            part = todo[i:i + chunk]
            done = run_all(run, [(ns.duration, o) for _, o in part], jobs=ns.jobs, label=lambda j: " ".join(j[1]))
            res.update({k: r for (k, _), r in zip(part, done)})
            also_keys.difference_update(k for k, _ in part)
            cache.write_text(json.dumps({k: v for k, v in res.items() if k not in also_keys}, indent=1))

    for s in seeds:                 # one seed at a time over every condition: a cut run leaves whole seeds
        for c in conds:
            ensure([(f"{c}|fixed|{v:g}|{s}", CONDITIONS[c] + [f"trigger.ra_lim={v:.6g}", f"seed={s}"])
                    for v in limits if "fixed" in parts]
                   + [(f"{c}|budget|{b:g}|{s}", CONDITIONS[c] + ["trigger.kind=budget", f"trigger.budget_per_min={b:g}",
                                                                f"seed={s}"] + budget_set)
                      for b in budgets if "budget" in parts])
    if "report" not in parts:
        return 0
    for path in [v for v in ns.also.split(",") if v]:           # read-only caches (e.g. a fixed sweep)
        also = json.loads(Path(path).read_text())
        why = meta_mismatch(also, meta)
        if why:
            print(f"budget.py: note: --also {path} was made with {why}", file=sys.stderr)
        for k, v in also.items():
            if k not in res:
                res[k] = v
                also_keys.add(k)
    base = json.loads(Path(ns.baseline).read_text()) if ns.baseline else {}
    missing = [f"{c}|{kind}|{x:g}|{s}" for c in conds for s in seeds
               for kind, xs in (("fixed", limits), ("budget", budgets)) for x in xs
               if f"{c}|{kind}|{x:g}|{s}" not in res]
    if missing:
        print(f"budget.py: {len(missing)} runs missing from the cache (first: {missing[0]}); "
              "run with --parts fixed,budget", file=sys.stderr)
        return 2

    seed_text = f"seeds {seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) else f"seeds {ns.seeds}"
    print(f"Budget trigger vs fixed R_A,lim, KF2s4m EBGC, {ns.duration:g} s, {seed_text} "
          f"(python benchmarks/budget.py --duration {ns.duration:g} --seeds {ns.seeds})")
    summary = {}
    for c in conds:
        rows = []
        fixed = {v: [res[f"{c}|fixed|{v:g}|{s}"] for s in seeds] for v in limits}
        for b in budgets:
            runs = [res[f"{c}|budget|{b:g}|{s}"] for s in seeds]
            q, rmse, nees, worst = pooled(runs)
            qs = [r["queries"] for r in runs]
            target = ns.duration / 60.0 * b
            ratio, best, se, (lo, hi) = paired_ratio(runs, fixed)
            old = ""
            if base and all(f"{c}|budget|{b:g}|{s}" in base for s in seeds):
                old_runs = [base[f"{c}|budget|{b:g}|{s}"] for s in seeds]
                o_ratio, _, o_se, _ = paired_ratio(old_runs, fixed)
                ch, ch_se = paired_change(runs, old_runs)
                old = f"{o_ratio:.2f} +- {o_se:.2f} | {ch:.2f} +- {ch_se:.2f}"
            summary[(c, b)] = dict(q=q, qmin=min(qs), qmax=max(qs), worst=worst, ratio=ratio, se=se, lo=lo,
                                   hi=hi, old=old, verdict=verdict(ratio, lo, hi))
            rows.append([f"{b:g}", f"{target:g}", f"{q:.1f} ({min(qs)}-{max(qs)})", f"{100 * (q / target - 1):+.1f}",
                         worst, math.ceil(b - 1e-9), f"{rmse:.4f}", f"{best:.4f}", f"{ratio:.2f} +- {se:.2f}",
                         f"{lo:.2f}-{hi:.2f}", summary[(c, b)]["verdict"], f"{nees:.1f}", gate_share(runs)]
                        + ([old] if base else []))
        print(f"\n{c} ({' '.join(CONDITIONS[c]) or 'navigation.path=square, speed 0.14 m/s'}):")
        print(fmt_table(["B /min", "10B", "queries (min-max)", "dev %", "max 60 s", "cap", "RMSE [m]",
                         "best fixed", "ratio +- SE", "90 %", "<= 1.1", "NEES xy", "gate shut %"]
                        + (["baseline ratio | new / baseline"] if base else []), rows))
        rows = []
        for v in limits:
            q, rmse, nees, worst = pooled(fixed[v])
            rows.append([f"{v:.3g}", f"{q:.1f}", f"{rmse:.4f}", f"{nees:.1f}", worst])
        f_pts = [pooled(fixed[v])[:2] for v in limits]
        fit = monotone_curve([p[0] for p in f_pts], [p[1] for p in f_pts])
        resid = np.array([math.log(r / fit(q)) for q, r in f_pts if q > 0 and math.isfinite(fit(q))])
        rough = float(np.sqrt(np.mean(resid ** 2))) if resid.size else math.nan
        print(f"fixed R_A,lim on {c} (roughness: rms of log(RMSE / monotone fit) over the limits {rough:.2f}, "
              f"largest {np.abs(resid).max() if resid.size else math.nan:.2f}):")
        print(fmt_table(["R_A,lim", "queries", "RMSE [m]", "NEES xy", "max 60 s"], rows))

    cell = lambda v: f"{v['ratio']:.2f} +- {v['se']:.2f} {v['verdict']}"
    print("\nSummary, RMSE / best fixed at the same queries (<= 1.1 is the goal), +- paired bootstrap SE over "
          "seeds; holds / fails: the 90 % interval is on that side of 1.1, ?: it straddles 1.1:")
    print(fmt_table(["condition"] + [f"B={b:g}" for b in budgets],
                    [[c] + [cell(summary[(c, b)]) for b in budgets] for c in conds]))
    if base:
        print("\nBaseline (--baseline): its ratio to the same fixed curve | new RMSE / baseline RMSE +- SE:")
        print(fmt_table(["condition"] + [f"B={b:g}" for b in budgets],
                        [[c] + [summary[(c, b)]["old"] for b in budgets] for c in conds]))
    vals = list(summary.values())
    rel = [v["se"] / v["ratio"] for v in vals]
    geo = math.exp(np.mean([math.log(v["ratio"]) for v in vals]))
    print(f"cells <= 1.1: {sum(v['ratio'] <= 1.1 for v in vals)} of {len(vals)} (by the 90 % interval: "
          f"{sum(v['verdict'] == 'holds' for v in vals)} hold, {sum(v['verdict'] == 'fails' for v in vals)} fail, "
          f"{sum(v['verdict'].endswith('?') for v in vals)} undecided); geometric mean ratio {geo:.2f}; "
          f"relative SE median {100 * np.median(rel):.0f} %, max {100 * max(rel):.0f} %")
    in_budget = sum(abs(summary[(c, b)]["q"] / (ns.duration / 60.0 * b) - 1) <= 0.1 for c, b in summary)
    every_seed = sum(abs(summary[(c, b)][k] / (ns.duration / 60.0 * b) - 1) <= 0.1 + 1e-9
                     for c, b in summary for k in ("qmin", "qmax")) // 2
    over = [k for k, v in summary.items() if v["worst"] > math.ceil(k[1] - 1e-9)]
    print(f"queries within +-10 % of 10 B: mean in {in_budget} of {len(summary)} cells, every seed in "
          f"{every_seed}; cells with more than ceil(B) in a 60-s window: {len(over)}")

    # the fixed limit that sends the budget's count, run: the monotone fit smooths a rough curve
    if "direct" in parts:
        wanted = set(parse_cells(ns.direct_cells))
        cells = [(c, b) for c in conds for b in budgets if not wanted or (c, b) in wanted]
        rows, plan = [], []
        for c, b in cells:
            fixed = {v: [res[f"{c}|fixed|{v:g}|{s}"] for s in seeds] for v in limits}
            runs = [res[f"{c}|budget|{b:g}|{s}"] for s in seeds]
            lim = interp_loglog(pooled(runs)[0], [pooled(fixed[v])[0] for v in limits], limits)
            if math.isfinite(lim):
                plan.append((c, b, lim, runs))
        ensure([(f"{c}|direct|{b:g}|{lim:.6g}|{s}", CONDITIONS[c] + [f"trigger.ra_lim={lim:.6g}", f"seed={s}"])
                for c, b, lim, _ in plan for s in seeds])
        for c, b, lim, runs in plan:
            direct = [res[f"{c}|direct|{b:g}|{lim:.6g}|{s}"] for s in seeds]
            q, rmse, _, worst = pooled(direct)
            ratio, se = paired_change(runs, direct)
            rows.append([c, f"{b:g}", f"{lim:.3g}", f"{q:.1f}", worst, f"{rmse:.4f}", f"{pooled(runs)[1]:.4f}",
                         f"{ratio:.2f} +- {se:.2f}", f"{summary[(c, b)]['ratio']:.2f}"])
        print(f"\nThe fixed R_A,lim interpolated to the budget's queries, run on {seed_text}: budget RMSE / its RMSE "
              "(+- paired bootstrap SE) beside the ratio to the monotone fit")
        print(fmt_table(["condition", "B /min", "R_A,lim", "queries", "max 60 s", "fixed RMSE", "budget RMSE",
                         "budget / fixed", "budget / fit"], rows))
        if rows:
            direct_r = np.array([float(r[7].split()[0]) for r in rows])
            fit_r = np.array([float(r[8]) for r in rows])
            gap = np.log(direct_r / fit_r)          # log(fit RMSE / direct RMSE): > 0, the fit above the run
            over = sum(int(r[4]) > math.ceil(float(r[1]) - 1e-9) for r in rows)
            print(f"budget / fixed at the count <= 1.1 in {int(np.sum(direct_r <= 1.1))} of {len(rows)} (geometric "
                  f"mean {math.exp(np.mean(np.log(direct_r))):.2f}), budget / fit in {int(np.sum(fit_r <= 1.1))} "
                  f"(geometric mean {math.exp(np.mean(np.log(fit_r))):.2f}); the fit over the direct run: "
                  f"geometric mean {math.exp(gap.mean()):.2f}, spread (sd of log) {gap.std(ddof=1) if gap.size > 1 else 0:.2f}; "
                  f"the direct fixed limit breaks the budget's window (more than ceil(B) in some 60 s) in {over} of "
                  f"{len(rows)} cells")

    # one fixed limit, tuned on the square, elsewhere (first seed: the query count barely moves with it)
    if "square" in conds and len(conds) > 1 and "transfer" in parts:
        sq = [pooled([res[f"square|fixed|{v:g}|{s}"] for s in seeds])[0] for v in limits]
        rows, jobs, plan = [], [], []
        for b in budgets:
            target = ns.duration / 60.0 * b
            lim = interp_loglog(target, sq, limits)         # queries fall with the limit: log lim vs log queries
            if math.isfinite(lim):
                plan.append((b, target, lim))
                jobs += [(f"{c}|fixed_from_square|{b:g}|{lim:.6g}|{seeds[0]}",
                          CONDITIONS[c] + [f"trigger.ra_lim={lim:.6g}", f"seed={seeds[0]}"]) for c in conds if c != "square"]
        ensure(jobs)
        for b, target, lim in plan:
            row = [f"{b:g}", f"{target:g}", f"{lim:.3g}"]
            for c in conds:
                if c != "square":
                    q = res[f"{c}|fixed_from_square|{b:g}|{lim:.6g}|{seeds[0]}"]["queries"]
                    row.append(f"{q} ({100 * (q / target - 1):+.0f} %) / {res[f'{c}|budget|{b:g}|{seeds[0]}']['queries']}")
            rows.append(row)
        print(f"\nOne fixed R_A,lim (meets 10 B on the square) elsewhere, seed {seeds[0]}: "
              "queries (deviation) / the budget trigger's queries")
        print(fmt_table(["B /min", "10B", "R_A,lim"] + [c for c in conds if c != "square"], rows))

    _plot(res, conds, budgets, limits, seeds, out / "budget_pareto.png", base)
    print(f"\nPareto plot: {out / 'budget_pareto.png'}; runs: {cache}")
    return 0


def _plot(res, conds, budgets, limits, seeds, path, base=None):
    """RMSE against queries per condition: the fixed limits (points and their monotone fit), the budget
    runs with the 90 % interval of their ratio to the fit (drawn around the fit at their queries), and
    the baseline controller's budget runs if given."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker
    fig, axes = plt.subplots(1, len(conds), figsize=(4.2 * len(conds), 3.8), squeeze=False)
    for ax, c in zip(axes[0], conds):
        fixed = {v: [res[f"{c}|fixed|{v:g}|{s}"] for s in seeds] for v in limits}
        f = sorted(pooled(runs)[:2] for runs in fixed.values())
        ax.plot(*zip(*f), "o", color="tab:gray", ms=4, label="fixed R_A,lim")
        curve = monotone_curve([p[0] for p in f], [p[1] for p in f])
        sent = [p[0] for p in f if p[0] > 0]
        if sent:                                  # the fit needs fixed limits that sent queries
            qq = np.geomspace(min(sent), max(sent), 200)
            ax.plot(qq, [curve(q) for q in qq], "-", color="tab:gray", lw=1, label="monotone fit")
        for b in budgets:
            runs = [res[f"{c}|budget|{b:g}|{s}"] for s in seeds]
            q, r = pooled(runs)[:2]
            ratio, best, se, (lo, hi) = paired_ratio(runs, fixed, n_boot=500)
            ax.errorbar([q], [r], yerr=[[r - best * lo], [best * hi - r]], fmt="s", color="tab:red", ms=5,
                        label="budget B /min (90 %)" if b == budgets[0] else None)
            ax.annotate(f"{b:g}", (q, r), textcoords="offset points", xytext=(4, 4), fontsize=8, color="tab:red")
            if base and all(f"{c}|budget|{b:g}|{s}" in base for s in seeds):
                qo, ro = pooled([base[f"{c}|budget|{b:g}|{s}"] for s in seeds])[:2]
                ax.plot([qo], [ro], "x", color="tab:blue", label="baseline controller" if b == budgets[0] else None)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))    # no overlapping minor labels
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
        ax.set_xticks([q for q in (3, 5, 10, 20, 40, 80, 160) if f[0][0] * 0.8 <= q <= f[-1][0] * 1.25])
        ax.set_xlabel("queries in the run (mean over seeds)")
        ax.set_title(c)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(f"position RMSE [m], pooled over {len(seeds)} seeds")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
