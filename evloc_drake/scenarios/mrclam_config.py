"""MRCLAM replay as a diagram file (``kind: mrclam``): ``evloc run diagrams/mrclam6.yaml``.

The file is a :class:`MrclamExperiment`: the run fields of :class:`MrclamRun` at its top level (the data
folder, the landmark mode, the advanced robots, the fusion, the network) and ``variants``, the rows (DR,
TCLA, ECLA, ...), each a list of ``key=value`` overrides of those fields (``method=tcla``).  ``evloc run
--set key=value`` applies to every row after the row's own overrides (a row whose own setting is replaced
is labelled so, ``ECLA [fusion=kf]``).  Values are checked at load time: a bad one is a one-line
:class:`~evloc_drake.validation.ConfigError` (``evloc`` exits with code 2).

``data``: an ``MRCLAM_DatasetN`` folder.  An absolute path is taken as is; a relative one is looked up
from the current folder, then from the diagram file's folder, then, when it names a folder under
``shared/data/``, the way the project finds its shared data (``$EVLOC_DATA``, or a ``shared/data``
found walking up from the current folder: :func:`evloc_drake.data.mrclam.find_data_dir`).  A folder
that is not a data set is a ConfigError naming the missing files.

Each row is one replay of :mod:`evloc_drake.estimation.mrclam_replay` (``fusion: kf | ci``) or of
:mod:`evloc_drake.estimation.luft_replay` (``fusion: luft``, the default; in-process delivery only).  With
``network.latency > 0`` or ``network.loss > 0`` the kf/ci rows run the Drake diagram of
:mod:`evloc_drake.systems.mrclam_replay` with the network of :class:`~evloc_drake.systems.group.Network`.

``results.json``: a list of rows, each with ``label``, ``rmse`` (pooled position RMSE of the evaluated
robots at the ground-truth stamps [m]), ``messages`` (sent + received, the thesis count), ``nees`` (mean
2-D position NEES, 2 = consistent), and ``heading_rmse``, ``bytes``, ``percent_of_reference``,
``refused`` (observations and messages refused, by reason, e.g. ``unknown_landmark``; ``lost``: messages
the network lost), ``exchanges`` (over a network, ECLA: opened, requested, complete, partial, retried),
``wall_s`` and the row's settings; with ``message_budget_per_min: B`` (ECLA rows; DR and TCLA rows are
labelled ``[no budget]``), ``budget``: ``sent`` (every message once), ``sent_per_min`` and ``most_in_60s``.
"""
# (no "from __future__ import annotations": pydrake.yaml reads the dataclass field types)

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

from evloc_drake.scenarios.config import (Variant, _override_key, assign_overrides, load_typed, load_yaml,
                                          read_config_text)
from evloc_drake.validation import ConfigError, check_fields

DEFAULT_DATA = "../shared/data/mrclam/MRCLAM_Dataset6"


@dataclass
class MrclamNetwork:
    latency: float = 0.0                # s, one way; 0 with loss 0: in-process delivery within the step
    jitter: float = 0.0                 # s, half-normal scale of the extra delay
    loss: float = 0.0                   # probability that a message is lost
    reply_timeout: float = 1.0          # s, an ECLA requester gives up this long after its request
    retries: int = 0                    # ECLA: a lost request or reply is retried at most this often per neighbour
    retry_after: float = 0.3            # s before the first retry (then x retry_backoff each time)
    retry_backoff: float = 1.5


@dataclass
class MrclamRun:
    data: str = DEFAULT_DATA            # an MRCLAM_DatasetN folder (see the module docstring)
    landmarks: bool = False             # every robot also fuses landmark range/bearing (fusion luft)
    advanced: List[int] = field(default_factory=lambda: [1])   # robots with a global pose (G_RA)
    method: str = "ecla"                # dr | tcla | ecla
    fusion: str = "luft"                # luft | kf | ci
    ra_lim: float = 0.0                 # ECLA R_A,lim; 0: from the priors, 9 pi sigma_rho^2 / A_R
    duration: float = 0.0               # s replayed from the start; 0: the whole data set
    seed: int = 0                       # the advanced robots' global-pose noise and the network's loss
    message_budget_per_min: float = 0.0  # ECLA: > 0: one R_A,lim shared by the group, adapted to this budget
    network: MrclamNetwork = field(default_factory=MrclamNetwork)


@dataclass
class MrclamExperiment:
    kind: str = "mrclam"
    title: str = ""
    description: str = ""
    reference: str = "TCLA"             # label of the row whose messages the others are a percentage of
    data: str = DEFAULT_DATA
    landmarks: bool = False
    advanced: List[int] = field(default_factory=lambda: [1])
    method: str = "ecla"
    fusion: str = "luft"
    ra_lim: float = 0.0
    duration: float = 0.0
    seed: int = 0
    message_budget_per_min: float = 0.0
    network: MrclamNetwork = field(default_factory=MrclamNetwork)
    variants: List[Variant] = field(default_factory=list)

    def base(self) -> MrclamRun:
        return MrclamRun(**{f.name: dataclasses.replace(getattr(self, f.name))
                            if dataclasses.is_dataclass(getattr(self, f.name)) else getattr(self, f.name)
                            for f in dataclasses.fields(MrclamRun)})


_CHOICES = {"method": ("dr", "tcla", "ecla"), "fusion": ("luft", "kf", "ci")}
_RANGES = {"ra_lim": (0.0, 1e6, True), "message_budget_per_min": (0.0, 1e6, True), "duration": (0.0, 1e6, True), "seed": (0, 2**31 - 1, True),
           "network.latency": (0.0, 60.0, True), "network.jitter": (0.0, 60.0, True),
           "network.loss": (0.0, 1.0, True), "network.reply_timeout": (0.0, 600.0, False),
           "network.retries": (0, 10, True), "network.retry_after": (0.0, 600.0, False),
           "network.retry_backoff": (1.0, 10.0, True)}


def validate_run(run: MrclamRun) -> MrclamRun:
    """Check every value; ConfigError naming the field, the value and what is allowed."""
    check_fields(run, _CHOICES, _RANGES)
    if run.landmarks and run.fusion != "luft":
        raise ConfigError(f"landmarks = true needs fusion = luft (fusion = {run.fusion!r})")
    if any(r not in range(1, 6) for r in run.advanced) or len(set(run.advanced)) != len(run.advanced):
        raise ConfigError(f"advanced = {run.advanced!r} is not allowed: distinct MRCLAM robot ids 1-5 (or [])")
    if not run.advanced and not run.landmarks and run.method != "dr":
        raise ConfigError("advanced = [] is not allowed without landmarks = true: no robot would know its "
                          "global pose (thesis condition 6)")
    from evloc_drake.estimation.mrclam_replay import ReplayConfig
    n_robots, Ts = 5, ReplayConfig.Ts
    if run.message_budget_per_min * Ts / 60.0 > n_robots:
        raise ConfigError(f"message_budget_per_min = {run.message_budget_per_min:g} is more than one message per "
                          f"robot per step (at most {60.0 * n_robots / Ts:g} for {n_robots} robots at Ts = {Ts:g} s)")
    if uses_network(run) and run.fusion == "luft" and run.method != "dr":
        raise ConfigError(f"network.latency = {run.network.latency:g}, network.loss = {run.network.loss:g} "
                          "need fusion = kf or ci (fusion = luft replays with in-process delivery only)")
    return run


def uses_network(run: MrclamRun) -> bool:
    n = run.network
    return n.latency > 0.0 or n.loss > 0.0 or n.jitter > 0.0


def parse_mrclam_experiment(text, source="<string>") -> MrclamExperiment:
    raw = load_yaml(text, source)
    if isinstance(raw, dict) and raw.get("kind", "mrclam") != "mrclam":
        raise ConfigError(f"kind = {raw.get('kind')!r} is not allowed here; allowed values: mrclam")
    exp = load_typed(MrclamExperiment, raw, source)
    validate_run(exp.base())
    for i, v in enumerate(exp.variants):
        try:
            apply_mrclam_overrides(exp.base(), v.set)
        except ConfigError as e:
            raise ConfigError(f"variants[{i}] ({v.label}): {e}") from None
    return exp


def load_mrclam_experiment(path) -> MrclamExperiment:
    return parse_mrclam_experiment(read_config_text(path), source=str(path))


def apply_mrclam_overrides(run: MrclamRun, assignments) -> MrclamRun:
    """``key=value`` overrides (``method=tcla``, ``network.loss=0.3``, ``advanced=[]``), then validate."""
    return validate_run(assign_overrides(run, assignments, "method=tcla"))


def mrclam_rows(exp: MrclamExperiment, extra_overrides=None):
    """(label, MrclamRun) per row (the base alone when there are none).  The caller's overrides apply
    after the row's own; a row whose own setting one replaces is labelled so (``ECLA [fusion=kf]``)."""
    extra = list(extra_overrides or [])
    rows = exp.variants or [Variant(label=exp.method.upper(), set=[])]
    out = []
    for v in rows:
        own = {_override_key(o) for o in v.set}
        clash = [o for o in extra if _override_key(o) in own]
        label = v.label + (f" [{', '.join(clash)}]" if clash else "")
        run = apply_mrclam_overrides(exp.base(), list(v.set) + extra)
        if run.message_budget_per_min > 0 and run.method != "ecla":    # only ECLA's event has a limit
            label += " [no budget]"
        out.append((label, run))
    return out


# ---------------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------------

def resolve_data(text, diagram_dir=None) -> Path:
    """The data folder named by ``data`` (see the module docstring); ConfigError when none is found or
    the folder is not an MRCLAM data set."""
    from evloc_drake.data import mrclam as mc
    p = Path(text).expanduser()
    cands = [p] if p.is_absolute() else [Path.cwd() / p] + ([Path(diagram_dir) / p] if diagram_dir else [])
    found = next((c for c in cands if c.is_dir()), None)
    if found is None and not p.is_absolute():
        parts = p.parts
        for i in range(len(parts) - 1):
            if parts[i] == "shared" and parts[i + 1] == "data" and i + 2 < len(parts):
                found = mc.find_data_dir("/".join(parts[i + 2:]))
                break
    if found is None:
        raise ConfigError(f"data = {text!r} is not allowed: no such folder (looked in the current folder"
                          f"{', the diagram file folder' if diagram_dir else ''} and the shared data, "
                          f"$EVLOC_DATA or shared/data walking up from the current folder)")
    return found


def load_data(text, diagram_dir=None):
    """The :class:`~evloc_drake.data.mrclam.MrclamDataset` of ``data``; a folder that is not a data set
    is a ConfigError naming what is missing."""
    from evloc_drake.data import mrclam as mc
    path = resolve_data(text, diagram_dir)
    try:
        return mc.load_mrclam(path)
    except FileNotFoundError as e:
        raise ConfigError(f"data = {text!r} is not allowed: {e}") from None


def check_landmarks(text, diagram_dir=None):
    """The landmark file of ``data`` for the landmark mode: a missing or malformed
    ``Landmark_Groundtruth.dat`` is a ConfigError naming the file and line (before anything runs)."""
    from evloc_drake.data import landmarks as lmk
    try:
        return lmk.load_landmarks(resolve_data(text, diagram_dir))
    except (FileNotFoundError, ValueError) as e:
        raise ConfigError(f"data = {text!r} is not allowed for landmarks = true: {e}") from None


# ---------------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------------

def replay_config(run: MrclamRun):
    """The :class:`~evloc_drake.estimation.mrclam_replay.ReplayConfig` of one row."""
    from evloc_drake.estimation import mrclam_replay as rp
    base = rp.ReplayConfig()
    lim = run.ra_lim if run.ra_lim > 0 else 9.0 * math.pi * base.sigma_rho**2 / base.robot_area
    n = run.network
    budget = run.message_budget_per_min if run.method == "ecla" else 0.0
    return rp.ReplayConfig(method=run.method, fusion=run.fusion, landmarks=run.landmarks, ra_lim=lim,
                           advanced=tuple(run.advanced), duration=run.duration if run.duration > 0 else math.inf,
                           seed=run.seed, retries=n.retries, retry_after=n.retry_after,
                           retry_backoff=n.retry_backoff, message_budget_per_min=budget, keep_log=budget > 0)


def run_row(run: MrclamRun, data) -> dict:
    """One replay: the row's numbers (see the module docstring for the fields)."""
    import numpy as np
    from evloc_drake.estimation import mrclam_replay as rp
    from evloc_drake.models import relative as rel
    cfg = replay_config(run)
    t0 = time.perf_counter()
    if uses_network(run) and run.method != "dr":
        from evloc_drake.systems import mrclam_replay as mr
        n = run.network
        res = mr.run_mrclam_diagram(data, cfg, mr.NetworkConfig(latency=n.latency, jitter=n.jitter, loss=n.loss,
                                                                reply_timeout=n.reply_timeout))
    else:
        res = rp.replay(data, cfg)
    wall = time.perf_counter() - t0
    idx = res._sel(None)
    d = rel.wrap(res.est[:, idx, 2] - res.truth[:, idx, 2])
    heading = float(np.sqrt(np.mean(d[res.valid[:, idx]] ** 2)))
    refused = {k: int(v) for k, v in res.refused.items() if v}
    if res.log is not None and res.log.lost:
        refused["lost"] = int(res.log.lost)
    budget, span = {}, float(res.t[-1] - res.t[0])
    if cfg.message_budget_per_min > 0 and res.log is not None and res.log.keep_entries:   # each message once, when sent
        from evloc_drake.estimation.budget import WINDOW, most_in_window
        sent = res.log.send_times()
        budget = dict(budget_per_min=cfg.message_budget_per_min, sent=len(sent),
                      sent_per_min=WINDOW * len(sent) / span, most_in_60s=most_in_window(sent))
    return dict(rmse=res.group_rmse(), messages=int(res.messages()), nees=res.nees_position(), budget=budget,
                heading_rmse=heading, bytes=int(res.log.total_bytes), wall_s=wall, refused=refused,
                steps=int(len(res.t)), span_s=span,
                evaluated=[r for r in res.robots if r not in cfg.advanced], ra_lim=cfg.ra_lim,
                exchanges=dict(getattr(res, "exchanges", {}) or {}),
                settings=dataclasses.asdict(run))


_DATA_CACHE = {}


def _cached_data(text, diagram_dir):
    """The data set of ``data`` (the last one loaded in this process is kept)."""
    key = (text, diagram_dir)
    if key not in _DATA_CACHE:
        _DATA_CACHE.clear()
        _DATA_CACHE[key] = load_data(text, diagram_dir)
    return _DATA_CACHE[key]


def _run_item(item):
    label, run, diagram_dir = item
    return dict(label=label, **run_row(run, _cached_data(run.data, diagram_dir)))


def format_table(rows, reference) -> str:
    ref = next((r for r in rows if r["label"] == reference), None)
    lines = [f"{'row':34s} {'RMSE m':>7s} {'NEES':>6s} {'head rad':>8s} {'msgs':>7s} {'% ref':>6s} "
             f"{'bytes':>9s} {'wall s':>6s}  refused"]
    lines.append("-" * len(lines[0]))
    for r in rows:
        pct = "" if ref is None or not ref["messages"] else f"{r['percent_of_reference']:6.1f}"
        ref_txt = ", ".join(f"{k} {v}" for k, v in sorted(r["refused"].items()))
        lines.append(f"{r['label'][:34]:34s} {r['rmse']:7.3f} {r['nees']:6.2f} {r['heading_rmse']:8.3f} "
                     f"{r['messages']:7d} {pct:>6s} {r['bytes']:9d} {r['wall_s']:6.1f}  {ref_txt}")
    return "\n".join(lines)


def run_mrclam_file(path, overrides=None, out_dir="out", jobs=0) -> int:
    """``evloc run`` for a ``kind: mrclam`` file: every row, the table, results.json."""
    from evloc_drake.analysis.metrics import json_text
    from evloc_drake.scenarios.parallel import default_jobs, run_all
    exp = load_mrclam_experiment(path)
    runs = mrclam_rows(exp, overrides)
    diagram_dir = str(Path(path).resolve().parent)
    for d in {r.data for _, r in runs}:
        resolve_data(d, diagram_dir)             # a bad folder is reported before anything runs
    _cached_data(runs[0][1].data, diagram_dir)  # and one that is not a data set
    for d in {r.data for _, r in runs if r.landmarks}:
        check_landmarks(d, diagram_dir)          # and a landmark file that cannot be read
    jobs = min(default_jobs(jobs), len(runs))
    print(f"{exp.title or 'MRCLAM'}: {len(runs)} replay(s), {jobs} process(es)", file=sys.stderr)
    rows = run_all(_run_item, [(label, run, diagram_dir) for label, run in runs], jobs,
                   label=lambda item: str(item[0]))
    reference = next((label for (label, _), v in zip(runs, exp.variants) if v.label == exp.reference),
                     exp.reference)
    ref = next((r for r in rows if r["label"] == reference), None)
    for r in rows:
        r["percent_of_reference"] = (100.0 * r["messages"] / ref["messages"]) if ref and ref["messages"] else None
    print(exp.title)
    print(format_table(rows, reference))
    print(f"data {resolve_data(runs[0][1].data, diagram_dir).resolve()}; RMSE and NEES over the robots not in advanced; "
          f"messages = sent + received (% of the {reference} row)")
    for r in rows:
        b = r["budget"]
        if b:
            print(f"{r['label']}: group budget {b['budget_per_min']:g}/min: {b['sent']} sent, {b['sent_per_min']:.1f} "
                  f"per min ({100.0 * (b['sent_per_min'] / b['budget_per_min'] - 1.0):+.1f} %), at most "
                  f"{b['most_in_60s']} in any 60 s (window {math.floor(b['budget_per_min'] + 1e-9)})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json_text(rows))
    print(f"results.json written to {out}/")
    return 0
