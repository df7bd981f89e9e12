"""``evloc`` command line: run a diagram file, sweep a parameter, drive the HIL bridge.

    evloc run [FILE] [--set key=value ...] [--out DIR] [--jobs N] [--meshcat [--realtime RATE]]
    evloc sweep FILE --param P --values V1 V2 ... [--seeds N] [--jobs N] [--scheduler ADDRESS]
    evloc hil demo [FILE] [--duration S] [--out DIR] [--set key=value ...]
    evloc hil run FILE --can INTERFACE:CHANNEL [--mavlink URL] [--duration S] [--set key=value ...] [--record DIR]
    evloc hil replay --record DIR
    evloc export-c NAME --out DIR [--float32]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from evloc_drake.analysis.metrics import json_text

DEFAULT_DIAGRAM = "differential_square_30min.yaml"


def diagram_path(name):
    """A diagram file: a path, or a name in ./diagrams, or one shipped with the package."""
    if name is None:
        name = DEFAULT_DIAGRAM
    p = Path(name)
    if p.exists():
        return p
    for base in (Path.cwd() / "diagrams", Path(__file__).resolve().parent / "diagrams",
                 Path(__file__).resolve().parent.parent / "diagrams"):
        for cand in (base / name, base / f"{name}.yaml"):
            if cand.exists():
                return cand
    from evloc_drake.scenarios.config import ConfigError
    raise ConfigError(f"diagram file {name!r} not found (looked in ., ./diagrams and the installed diagrams)")


def _is_coop(path, kind="coop"):
    """A cooperative (group) diagram file carries ``kind: coop`` at its top level (an MRCLAM replay
    ``kind: mrclam``).  A file that cannot be read or parsed is not one; the loader then reports why."""
    from evloc_drake.scenarios.config import ConfigError, load_yaml, read_config_text
    try:
        raw = load_yaml(read_config_text(path), str(path))
    except ConfigError:
        return False
    return isinstance(raw, dict) and raw.get("kind") == kind


def _run_one(args):
    label, scenario, progress, *view = args
    from evloc_drake.scenarios.builder import run_scenario
    return run_scenario(scenario, label=label, progress=progress,
                        **(view[0].run_kwargs(label, scenario) if view and view[0] else {}))


def _map(fn, items, jobs, label=lambda item: str(item[0])):
    from evloc_drake.scenarios.parallel import run_all
    return run_all(fn, items, jobs, label=label)


def _jobs(n):
    from evloc_drake.scenarios.parallel import default_jobs
    return default_jobs(n)


def cmd_run(ns):
    from evloc_drake.analysis import metrics, plots
    from evloc_drake.scenarios.config import _override_key, load_experiment, variant_scenarios
    from evloc_drake.systems.ports import FILTER_STATS
    path = diagram_path(ns.file)
    if _is_coop(path):
        from evloc_drake.scenarios.coop import run_coop_file
        view = _live_view(ns)
        rc = run_coop_file(path, ns.set, ns.out, ns.jobs, view=view)
        if view is not None:
            view.hold(sys.stdin)
        return rc
    if _is_coop(path, "mrclam"):
        from evloc_drake.scenarios.mrclam_config import run_mrclam_file
        return run_mrclam_file(path, ns.set, ns.out, ns.jobs)
    exp = load_experiment(path)
    runs = variant_scenarios(exp, ns.set)
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(ns.jobs)
    view = _live_view(ns)
    if view is not None:                        # the view lives in this process: the runs too
        jobs = 1
    print(f"{exp.title or exp.scenario.name}: {len(runs)} run(s) of {runs[0][1].duration:g} s simulated, "
          f"{jobs} process(es)", file=sys.stderr)
    results = _map(_run_one, [(label, sc, jobs == 1, view) for label, sc in runs], jobs)
    rows = [r.metrics for r in results]
    if exp.reference:
        metrics.add_improvement(rows, exp.reference)
    profiles = sorted({sc.profile for _, sc in runs})
    durations = sorted({sc.duration for _, sc in runs})
    title = exp.title or exp.scenario.name
    if any(_override_key(item) == "duration" for item in ns.set):
        title += f"; --set duration, the file's {exp.scenario.duration:g} s overridden"   # the title names its own length
    print(f"{title}  [profile {', '.join(profiles)}; "
          f"{', '.join(f'{d:g}' for d in durations)} s simulated]")
    print(metrics.format_table(rows))
    print()
    for r in results:
        print(f"{r.label}: {r.scenario.duration:g} s simulated in {r.wall_time:.2f} s wall "
              f"({r.realtime_factor:.0f}x real time); rejected z_v {int(r.stats[-1, FILTER_STATS.rejected_z_v])}, "
              f"global corrections {int(r.stats[-1, FILTER_STATS.global_corrections])}{_gates_and_budget(r)}")
    lim = next((sc.trigger.ra_lim for _, sc in runs if hasattr(sc.trigger, "ra_lim")), None)
    plots.trajectory(results, out / "trajectory.png", max_time=min(r.scenario.duration for r in results))
    plots.trajectory(results, out / "trajectory_first_lap.png", max_time=60.0)
    plots.ra_over_time(results, out / "ra.png", ra_lim=lim, max_time=120.0)
    plots.error_over_time(results, out / "error.png")
    (out / "results.json").write_text(json_text([r.metrics.as_dict() for r in results]))
    print(f"plots and results.json written to {out}/")
    if view is not None:
        view.hold(sys.stdin)
    return 0


GATE_NAMES = {"gps_gate": "GPS gate (N_sat)", "abrupt_motion": "abrupt-motion gate"}


def _gates_and_budget(r):
    """The run line's tail: each request gate's closed share and how long it held a request, and a budget
    trigger's target against the queries sent (so a budget a gate makes unreachable is said, not hidden).
    Nothing for a run without a link or with a local-only trigger."""
    if r.scenario.global_sensor == "none":
        return ""
    parts = []
    T = r.scenario.duration
    for name, (closed, held) in r.gates.items():
        parts.append(f"{GATE_NAMES.get(name, name)} closed {100 * closed / T:.1f} % of the run, "
                     f"requests held {held:.0f} s in all")
    trig = r.scenario.trigger
    per_min = getattr(trig, "queries_per_min", None)
    if per_min:
        target = per_min * T / 60.0
        q = r.metrics.global_queries
        source = f" ({trig.budget_bytes_per_s:g} B/s)" if getattr(trig, "budget_bytes_per_s", 0) else ""
        dev = round(100 * (q / target - 1), 1) + 0.0         # + 0.0: no "-0.0 %"
        parts.append(f"budget {per_min:.4g}/min{source}: {q} {'query' if q == 1 else 'queries'} of "
                     f"{target:.4g} ({dev:+.1f} %)")
    return "".join("; " + p for p in parts)


def _live_view(ns):
    """The Meshcat view of ``--meshcat`` (None without the flag: nothing is created)."""
    if not getattr(ns, "meshcat", False):
        return None
    from evloc_drake.scenarios.live_view import LiveView
    view = LiveView(ns.meshcat_port, ns.realtime)
    print(f"live view: {view.url}", file=sys.stderr, flush=True)
    return view


def _sweep_point(args):
    label, scenario = args
    from evloc_drake.scenarios.builder import run_scenario
    r = run_scenario(scenario, label=label)
    return label, scenario.seed, r.metrics.as_dict()


def sweep_runs(exp, param, values, seeds, extra=None):
    """(label, scenario) for every variant of the file (or its base scenario), value and seed."""
    from evloc_drake.scenarios.config import apply_overrides, variant_overrides
    variants = [(v.label, list(v.set)) for v in exp.variants] or [("", [])]
    items = []
    for vlabel, vset in variants:
        for v in values:
            for s in range(seeds):
                sc = apply_overrides(exp.scenario, variant_overrides(vset, extra) + [f"{param}={v}",
                                                                             f"seed={exp.scenario.seed + s}"])
                items.append(((vlabel + " " if vlabel else "") + f"{param}={v}", sc))
    return items


def cmd_sweep(ns):
    from evloc_drake.analysis import plots
    from evloc_drake.scenarios.config import load_experiment
    path = diagram_path(ns.file)
    if _is_coop(path):
        from evloc_drake.scenarios.coop import sweep_coop_file
        return sweep_coop_file(path, ns.param, ns.values, ns.seeds, ns.set, ns.out, ns.jobs, ns.scheduler)
    exp = load_experiment(path)
    param = ns.param or exp.sweep.param
    values = ns.values or exp.sweep.values
    seeds = ns.seeds or exp.sweep.seeds
    if not param or not values:
        from evloc_drake.scenarios.config import ConfigError
        raise ConfigError("sweep needs --param and --values (or a sweep: section in the diagram file)")
    items = sweep_runs(exp, param, values, seeds, ns.set)
    print(f"sweep {param} over {len(values)} values x {seeds} seeds = {len(items)} runs", file=sys.stderr)
    from evloc_drake.scenarios.parallel import run_all
    results = run_all(_sweep_point, items, ns.jobs, ns.scheduler, label=lambda item: f"{item[0]} seed {item[1].seed}")
    table = sweep_table(values, seeds, results, param)
    print(table["text"])
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    plots.sweep(table["values"], table["error_mean"], table["queries_mean"], out / "sweep.png", param=param,
                error_std=table["error_std"], query_std=table["queries_std"])
    (out / "sweep.json").write_text(json_text({k: v for k, v in table.items() if k != "text"}))
    print(f"Spearman rho (value, queries) = {table['rho_queries']:.3f}; (value, error %) = "
          f"{table['rho_error']:.3f}")
    print(f"plot written to {out}/sweep.png")
    return 0


def _finite_mean(field):
    """Mean of ``field`` over the runs that report a finite value (nan if none does)."""
    def stat(runs):
        v = np.array([r.get(field, np.nan) for r in runs], dtype=float)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")
    return stat


def sweep_table(values, seeds, results, param):
    """Table 9.3-style sweep (:func:`evloc_drake.analysis.metrics.sweep_table`) per variant of the file: per
    value, mean and sd of the error % and of the global queries, mean RMSE, mean 2-D NEES and the fraction
    of steps in its 95 % band; Spearman rho of the value with each (first variant)."""
    from evloc_drake.analysis import metrics
    col = metrics.column
    columns = [
        ("error_mean", "error %", "9.3f", col("error_pct")), ("error_std", "sd", "7.3f", col("error_pct", np.std)),
        ("queries_mean", "queries", "9.1f", col("global_queries")),
        ("queries_std", "sd", "7.1f", col("global_queries", np.std)), ("rmse_mean", "RMSE m", "8.4f", col("rmse")),
        ("nees_mean", "NEES xy", "8.2f", _finite_mean("mean_nees")),
        ("nees_in_band_mean", "in band", "7.3f", _finite_mean("nees_in_band"))]
    groups = {}
    for label, seed, m in results:
        prefix, _, value = label.rpartition(" ")
        groups.setdefault(prefix, []).append(dict(m, value=float(value.split("=", 1)[1])))
    tables = {p: metrics.sweep_table(param, values, rows, columns, value_width=10) for p, rows in groups.items()}
    first = next(iter(tables))
    table = dict(tables[first])
    if len(tables) > 1 or first:
        table["text"] = "\n\n".join(f"{p}:\n{t['text']}" for p, t in tables.items())
        table["variants"] = {p: {k: v for k, v in t.items() if k != "text"} for p, t in tables.items()}
    table.update(rho_queries=metrics.spearman_rho(values, table["queries_mean"]),
                 rho_error=metrics.spearman_rho(values, table["error_mean"]), seeds=seeds)
    return table


def cmd_hil(ns):
    from evloc_drake.bridge import hil_cli
    return hil_cli.main(ns)


def cmd_export_c(ns):
    """``evloc export-c NAME --out DIR [--float32]``: the variant as generated C99 (evloc_drake.codegen)."""
    from evloc_drake.validation import ConfigError
    try:
        from evloc_drake.codegen import export_c, kernel_for
        kernel = kernel_for(ns.name)
        gen = export_c(ns.name, ns.out, ns.float32, kernel)     # imports sympy
    except ImportError as e:
        raise ConfigError(f"export-c needs sympy ({e}); install it with pip install 'evloc-drake[codegen]'") from None
    except ValueError as e:
        raise ConfigError(str(e)) from None
    for fname in gen.files:
        print(Path(ns.out) / fname)
    return 0


def _count(minimum):
    """argparse type: an integer >= ``minimum``, refused with a message naming the value otherwise."""
    def parse(text):
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed: expected an integer >= {minimum}") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"{n} is not allowed: expected an integer >= {minimum}")
        return n
    return parse


def _rate(text):
    """argparse type: a real-time rate >= 0."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: expected a rate >= 0 (1 = real time)")
    return v


def add_meshcat_options(p, realtime=False):
    """``--meshcat`` and ``--meshcat-port`` (and ``--realtime`` for simulations) on parser ``p``."""
    p.add_argument("--meshcat", action="store_true",
                   help="live view in Drake's Meshcat: robots, estimates, 3-sigma ellipses, event and "
                        "correction markers (the URL, on 127.0.0.1, is printed)")
    p.add_argument("--meshcat-port", type=_count(1), default=None,
                   help="Meshcat's port (None: the first free one from 7000)")
    if realtime:
        p.add_argument("--realtime", type=_rate, default=0.0, metavar="RATE",
                       help="pace the simulation at RATE x real time, e.g. 1 to watch it "
                            "(default 0: as fast as it goes)")


def build_parser():
    from evloc_drake.validation import OneLineArgumentParser
    p = OneLineArgumentParser(prog="evloc", description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="simulate a diagram file and print its result table")
    r.add_argument("file", nargs="?", default=None, help=f"diagram YAML (default: {DEFAULT_DIAGRAM})")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a field (repeatable: --set a=1 --set b=2)")
    r.add_argument("--out", default="out", help="folder for the PNG plots and results.json (coop_results.json)")
    r.add_argument("--jobs", type=_count(0), default=0, help="parallel processes (0 = up to 2, one per core)")
    add_meshcat_options(r, realtime=True)
    r.set_defaults(fn=cmd_run)
    s = sub.add_parser("sweep", help="run variants of a diagram in parallel and plot the trade-off")
    s.add_argument("file")
    s.add_argument("--param", default=None, help="field to sweep, e.g. trigger.ra_lim")
    s.add_argument("--values", nargs="+", type=float, default=None, help="values of --param (default: the file's sweep:)")
    s.add_argument("--seeds", type=_count(1), default=None, help="seeds per value (default: the file's sweep:)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a field of every run (repeatable)")
    s.add_argument("--jobs", type=_count(0), default=0, help="parallel processes (0 = up to 2, one per core)")
    s.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://127.0.0.1:8786")
    s.add_argument("--out", default="out", help="folder for the trade-off PNG and the sweep JSON")
    s.set_defaults(fn=cmd_sweep)
    c = sub.add_parser("export-c", help="write a filter variant as dependency-free C99 (header + source)")
    c.add_argument("name", help="filter variant, e.g. KF2s4m, KF2e4m, EKF5s4m")
    c.add_argument("--out", required=True, help="folder for <name>.h and <name>.c")
    c.add_argument("--float32", action="store_true", help="single precision (float, sinf/cosf/sqrtf/atan2f)")
    c.set_defaults(fn=cmd_export_c)
    from evloc_drake.bridge.hil_args import add_hil_parser
    add_hil_parser(sub, cmd_hil)
    return p


def main(argv=None):
    """Run the command; a user error (bad file, bad ``--set``, missing or damaged data, a port in use)
    prints one line ``evloc: ...`` and returns 2, never a traceback."""
    from evloc_drake.validation import ConfigError, DataError
    ns = build_parser().parse_args(argv)
    try:
        return ns.fn(ns)
    except ConfigError as e:
        print(f"evloc: configuration error: {_one_line(e)}", file=sys.stderr)
    except DataError as e:
        print(f"evloc: data error: {_one_line(e)}", file=sys.stderr)
    except OSError as e:
        where = f" ({e.filename})" if getattr(e, "filename", None) and str(e.filename) not in str(e) else ""
        print(f"evloc: {_one_line(e)}{where}", file=sys.stderr)
    except KeyboardInterrupt:
        print("evloc: interrupted", file=sys.stderr)
        return 130
    return 2


def _one_line(e) -> str:
    return " ".join(str(e).split()) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
