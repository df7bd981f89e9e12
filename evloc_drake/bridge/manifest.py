"""``manifest.json`` of a HIL recording: which diagram, overrides and flags made it.

:func:`write_manifest` stores, in the recording folder, a copy of the diagram file
(``diagram.yaml``), the ``--set`` overrides, the station flags (robot id, set-points, endpoints,
duration) and the resolved scenario. :func:`replay_scenario` gives ``evloc hil replay DIR`` the
recorded scenario and flags, and refuses a diagram, override or flag that does not match the
recording (a wrong diagram used to replay "fine" with a difference of 6.1), naming the fields.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from evloc_drake.validation import ConfigError

MANIFEST = "manifest.json"
DIAGRAM_COPY = "diagram.yaml"
FLAGS = ("robot_id", "setpoints")
FLAG_DEFAULTS = {"robot_id": 0, "setpoints": False}
#: what one recording writes; a new recording into the same folder removes an earlier run's copies, so a
#: replay never mixes two runs (an Ackermann run writes no mavlink.tlog: the old one must not stay)
RECORDING_FILES = ("can.asc", "mavlink.tlog", "can.asc.polls.npz", "mavlink.tlog.polls.npz", "estimates.npz",
                   "summary.json", "start_pose.json", DIAGRAM_COPY)


def _plain(sc) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(sc), default=str))


def write_manifest(rec, *, diagram, overrides, scenario, flags: dict) -> Path:
    rec = Path(rec)
    rec.mkdir(parents=True, exist_ok=True)
    for name in RECORDING_FILES + (MANIFEST,):
        (rec / name).unlink(missing_ok=True)
    if diagram:
        shutil.copyfile(diagram, rec / DIAGRAM_COPY)
    m = {"diagram": str(diagram) if diagram else None,
         "diagram_copy": DIAGRAM_COPY if diagram else None,
         "overrides": list(overrides or ()), "flags": dict(flags), "scenario": _plain(scenario)}
    path = rec / MANIFEST
    path.write_text(json.dumps(m, indent=1))
    return path


def load_manifest(rec) -> dict | None:
    path = Path(rec) / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ConfigError(f"{path}: not a readable manifest ({e})") from None


def _diff(a, b, prefix="", default=None):
    """``(key, recorded, given)`` where they differ; a field the recording predates (missing from ``a``) is
    no difference while the given value is its ``default`` (the field did not exist, so it was not used)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        d = default if isinstance(default, dict) else {}
        for k in sorted(set(a) | set(b)):
            if k not in a and k in d and b.get(k) == d[k]:
                continue
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.", d.get(k))
        return out
    return [] if a == b else [(prefix[:-1], a, b)]


def replay_scenario(rec, manifest: dict, given_scenario, given_file, overrides, flags: dict):
    """The scenario and flags to replay ``rec`` with: the recorded ones when no FILE / ``--set`` /
    flag is given; otherwise the given ones, which must equal the recorded ones."""
    from evloc_drake.bridge.hil_cli import _scenario
    recorded_flags = manifest.get("flags", {})
    out_flags = {}
    bad = []
    for k in FLAGS:
        given = flags.get(k, FLAG_DEFAULTS[k])
        rec_v = recorded_flags.get(k, FLAG_DEFAULTS[k])
        if given != FLAG_DEFAULTS[k] and given != rec_v:
            bad.append(f"--{k.replace('_', '-')} {given} (recorded {rec_v})")
        out_flags[k] = rec_v
    if given_file is None:          # the recorded diagram; a --set given is compared on top of its overrides
        copy = Path(rec) / (manifest.get("diagram_copy") or DIAGRAM_COPY)
        sc = _scenario(str(copy) if copy.is_file() else None,
                       [*manifest.get("overrides", ()), *(overrides or ())])
    else:
        sc = given_scenario
    diffs = _diff(manifest.get("scenario", {}), _plain(sc), default=_plain(type(sc)()))
    # the replay's duration comes from the recording, not the scenario
    diffs = [d for d in diffs if d[0] != "duration"]
    if diffs:
        shown = ", ".join(f"{k} (recorded {a!r}, given {b!r})" for k, a, b in diffs[:4])
        more = f" and {len(diffs) - 4} more" if len(diffs) > 4 else ""
        bad.append(f"the scenario differs from the recording's: {shown}{more}")
    if bad:
        raise ConfigError(f"{Path(rec)}: recorded with {manifest.get('diagram')} "
                          f"{' '.join('--set ' + o for o in manifest.get('overrides', []))}".rstrip()
                          + f"; {'; '.join(bad)}; run `evloc hil replay --record {rec}` without FILE/--set "
                          "to use the recorded diagram")
    return sc, out_flags


def check_coop_scenario(rec, manifest: dict, sc) -> None:
    """Refuse a coop scenario (FILE / ``--set`` given to the replay) that differs from the recording's."""
    diffs = [d for d in _diff(manifest.get("scenario", {}), _plain(sc)) if d[0] != "duration"]
    if diffs:
        shown = ", ".join(f"{k} (recorded {a!r}, given {b!r})" for k, a, b in diffs[:4])
        more = f" and {len(diffs) - 4} more" if len(diffs) > 4 else ""
        raise ConfigError(f"{Path(rec)}: recorded with {manifest.get('diagram')}; the scenario differs from the "
                          f"recording's: {shown}{more}; run `evloc hil replay --record {rec}` without FILE/--set "
                          "to use the recorded diagram")
