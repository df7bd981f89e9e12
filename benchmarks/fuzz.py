"""Fuzz every decoder, loader and config path with random and mutated inputs (issue 10).

    python benchmarks/fuzz.py [--n N] [--seed S] [--only NAME ...]

Targets (each ``callable(rng, n) -> dict(inputs=, crashes=, implausible=, hangs=, ...)``):

* ``config_yaml``: diagram-file text (random documents over the schema, mutated copies of valid ones,
  YAML special forms) through ``parse_experiment``; one input in 20 as a file (bytes, some not UTF-8)
  through ``load_experiment``.  Documented error: ``ConfigError``.
* ``config_set``: ``--set key=value`` strings through ``apply_overrides``.  Documented: ``ConfigError``.
* ``coop_message``: the 79-byte cooperative message: random bytes, mutated valid messages and special
  float values through ``MessageValidator.check``; ``encode`` of extreme values.  Documented:
  ``ValueError`` from ``encode``/``decode`` (the validator itself must never raise).  A legitimate
  message follows each fuzzed one; a sender refused for longer than the resync rule allows counts as
  implausible (locked out); each accepted corrupted message may cost the next ``resync_after - 1``.
* ``mrclam``: a small synthetic MRCLAM data set, one to three files mutated per input (numbers replaced
  by 1e300, nan, 1_000, unicode digits, ...; lines cut, dropped, duplicated; bytes flipped or not UTF-8)
  through ``load_mrclam``.  Documented: ``DataError``, ``FileNotFoundError``, and a ``ValueError``
  (the type itself, not a subclass such as UnicodeDecodeError) whose message names the file.
* ``rosbag``: a 20-IMU-message synthetic ROS 1 bag with 1-8 bytes changed (or cut) through
  ``load_odom_imu_gps``.  One load costs ~80 ms (rosbags' reader set-up), so this target runs
  ``n // 50`` inputs (2 000 at the default N).  Documented: ``BagError``.
* every target of ``benchmarks/fuzz_bridge.py``'s ``TARGETS`` when that module exists.

Columns: ``crashes`` = exceptions outside the documented types; ``implausible`` = accepted inputs whose
values (non-finite, or beyond physical bounds) would reach a filter's state; ``hangs`` = inputs over the
per-input time bound (interrupted by SIGALRM).  Deterministic for a given ``--seed``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import math
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from evloc_drake.validation import ConfigError, DataError, OneLineArgumentParser

HERE = Path(__file__).resolve().parent
TIME_BOUND = 5.0          # s per input before it counts as a hang


class Hang(BaseException):
    """Raised by the alarm inside a call that exceeded TIME_BOUND (BaseException: no handler eats it)."""


@contextlib.contextmanager
def time_bound(seconds):
    if not hasattr(signal, "setitimer"):      # pragma: no cover - non-POSIX
        yield
        return

    def on_alarm(signum, frame):
        raise Hang()
    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class Tally:
    """Counters of one target, and the first few examples of each failure kind."""

    def __init__(self):
        self.d = dict(inputs=0, crashes=0, implausible=0, hangs=0, refused=0, accepted=0)
        self.examples = {"crashes": [], "implausible": [], "hangs": []}

    def add(self, kind, example=None):
        self.d[kind] += 1
        if example is not None and kind in self.examples and len(self.examples[kind]) < 5:
            self.examples[kind].append(example)

    def run(self, fn, documented, describe, bound=TIME_BOUND):
        """Call ``fn()``; classify its outcome.  Returns fn's value, or None when it raised."""
        self.d["inputs"] += 1
        try:
            with time_bound(bound):
                out = fn()
        except Hang:
            self.add("hangs", describe())
            return None
        except Exception as e:          # noqa: BLE001 - classifying is the point
            if documented(e):
                self.add("refused")
            else:
                self.add("crashes", f"{type(e).__name__}: {str(e)[:160]} <- {describe()}")
            return None
        self.add("accepted")
        return out

    def result(self):
        return dict(self.d, examples=self.examples)


def _short(x, n=120):
    r = repr(x)
    return r if len(r) <= n else r[:n] + "..."


# ============================================================================ config

SPECIAL_SCALARS = ["~", "null", ".nan", ".NaN", ".inf", "-.inf", "+.inf", "nan", "inf", "1e999", "-1e999",
                   "1e300", "-1e300", "010", "0o17", "0x1F", "0b101", "1:30", "1_000", "1e3", "1.5e-3", "-0",
                   "+5", "yes", "no", "on", "off", "true", "False", "''", '""', "[]", "{}", "[1]", "[1, 2]",
                   "[.nan, 0, 0]", "[1e300, 1, 1]", "[a]", "[[1]]", "{a: 1}", "*a", "&a 1", "!!float 1",
                   "!!int 1.5", "!!str 1", "!!binary aGk=", "!Foo {}", "2001-12-14", "12:30:00", "@", "`",
                   "%", "|", ">", "- 1", "? a", "a: b", "9" * 400, "0." + "0" * 400 + "1", "-1", "-1e-9",
                   "1e-320", "3e38", "KF2s4m", "ackermann", "camera", "gps", "square", "ellipse", "\t",
                   "'\\x00'", "\"\\u0000\"", "١٢", "１２"]


def _schema_paths():
    """(dotted path, python type) of every leaf field of Scenario, and the Experiment top-level keys."""
    from evloc_drake.scenarios.config import Scenario
    out = []

    def walk(obj, prefix):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(v, f"{prefix}{f.name}.")
            else:
                out.append((f"{prefix}{f.name}", type(v)))
    walk(Scenario(), "")
    return out


_NAMES = ["KF2s4m", "EKF5s4m", "EKF6e4m", "ODOMETRY", "ackermann", "differential", "camera", "gps", "none",
          "kalman", "simplified", "thesis", "timestamped", "ellipse", "trace", "periodic", "square", "circle",
          "bluetooth", "usb"]


def _random_scalar(rng, tp=None):
    r = rng.random()
    if tp is not None and r < 0.5:                            # a plausible value of the field's type
        if tp is float:
            return repr(float(rng.uniform(0.0, 2.0)))
        if tp is int:
            return str(int(rng.integers(0, 400)))
        if tp is bool:
            return str(bool(rng.random() < 0.5)).lower()
        if tp is str:
            return _NAMES[rng.integers(len(_NAMES))]
        if tp is list:
            return "[" + ", ".join(repr(float(x)) for x in rng.uniform(0, 1, int(rng.integers(0, 5)))) + "]"
    r = rng.random()
    if r < 0.45:
        return SPECIAL_SCALARS[rng.integers(len(SPECIAL_SCALARS))]
    if r < 0.65:
        return repr(float(rng.normal() * 10.0 ** rng.integers(-3, 6)))
    if r < 0.8:
        return str(int(rng.integers(-5, 1000)))
    if r < 0.9:
        n = int(rng.integers(0, 5))
        return "[" + ", ".join(_random_scalar(rng) for _ in range(n)) + "]"
    return "".join(chr(int(c)) for c in rng.integers(32, 127, rng.integers(1, 8)))


def _random_document(rng, paths):
    """A diagram file text: a few scenario fields nested as the schema says (sometimes misnested)."""
    lines = []
    if rng.random() < 0.3:
        lines.append(f"title: {_random_scalar(rng)}")
    lines.append("scenario:")
    chosen = [paths[i] for i in rng.choice(len(paths), size=int(rng.integers(1, 6)), replace=False)]
    tree = {}
    for path, tp in chosen:
        parts = path.split(".")
        if rng.random() < 0.05:
            parts[-1] = parts[-1] + "x"           # unknown key
        node = tree
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                break
        else:
            node[parts[-1]] = _random_scalar(rng, tp)

    def emit(node, indent):
        for k, v in node.items():
            if isinstance(v, dict):
                lines.append("  " * indent + f"{k}:")
                emit(v, indent + 1)
            else:
                lines.append("  " * indent + f"{k}: {v}")
    emit(tree, 1)
    if rng.random() < 0.2:
        lines.append("variants:")
        for _ in range(int(rng.integers(1, 3))):
            p, _tp = paths[rng.integers(len(paths))]
            lines.append(f"  - label: v{int(rng.integers(9))}")
            lines.append(f"    set: ['{p}={_random_scalar(rng)}']".replace("''", "'"))
    return "\n".join(lines) + "\n"


def _mutate_text(rng, text):
    b = list(text)
    for _ in range(int(rng.integers(1, 5))):
        op = rng.integers(6)
        i = int(rng.integers(0, len(b) + 1))
        if op == 0 and b:                                     # delete a run
            del b[i:i + int(rng.integers(1, 6))]
        elif op == 1:                                         # insert a special token
            b[i:i] = list(" " + SPECIAL_SCALARS[rng.integers(len(SPECIAL_SCALARS))])
        elif op == 2 and b:                                   # replace a char
            b[min(i, len(b) - 1)] = chr(int(rng.choice([9, 10, 32, 35, 38, 42, 45, 58, 91, 93, 123, 125, 33,
                                                        int(rng.integers(32, 127))])))
        elif op == 3:                                         # deep nesting
            b[i:i] = list("[" * int(rng.integers(50, 3000)))
        elif op == 4 and b:                                   # duplicate a line
            s = "".join(b)
            lines = s.splitlines(True)
            if lines:
                k = int(rng.integers(len(lines)))
                lines.insert(k, lines[k])
            b = list("".join(lines))
        else:                                                 # cut
            b = b[:i]
    return "".join(b)


_NOISE_FIELDS = ("gyro_noise", "gyro_bias_walk", "compass_noise", "compass_distortion", "accel_noise",
                 "camera_noise_xy", "camera_noise_theta", "camera_T_cam", "camera_T_cam_jitter", "gps_noise",
                 "gps_outage_rate", "gps_bias")


def _scenario_implausible(sc):
    """Why a validated Scenario could still hurt a run (non-finite, negative noise, wrong lengths), or ''."""
    bad = []

    def walk(obj, prefix):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v):
                walk(v, f"{prefix}{f.name}.")
            elif isinstance(v, float) and not (math.isfinite(v) and abs(v) < 1e12):
                bad.append(f"{prefix}{f.name}={v!r}")
            elif isinstance(v, list) and any(isinstance(x, float) and not (math.isfinite(x) and abs(x) < 1e12)
                                             for x in v):
                bad.append(f"{prefix}{f.name}={v!r}")
    walk(sc, "")
    for name in _NOISE_FIELDS:
        v = getattr(sc.sensors, name, 0.0)
        if v < 0:
            bad.append(f"sensors.{name}={v!r}")
    if len(sc.robot.x0) != 3:
        bad.append(f"robot.x0={sc.robot.x0!r}")
    if len(sc.navigation.origin) not in (0, 2):
        bad.append(f"navigation.origin={sc.navigation.origin!r}")
    if not (sc.Ts > 0 and sc.duration >= sc.Ts):
        bad.append(f"Ts={sc.Ts}, duration={sc.duration}")
    return "; ".join(bad)


def _config_base_texts():
    texts = [p.read_text() for p in sorted((HERE.parent / "diagrams").glob("*.yaml"))
             if "kind: coop" not in p.read_text()]
    texts += ["scenario:\n  duration: 60\n", "title: t\nscenario:\n  robot:\n    x0: [0.5, 0.5, 0]\n",
              "scenario:\n  filter:\n    name: EKF5s4m\n    Q: [1, 1, 1, 1, 1]\n  trigger:\n    ra_lim: 1.2\n",
              "variants:\n  - label: a\n    set: [trigger.ra_lim=0.8, duration=60]\n"]
    return texts


def fuzz_config_yaml(rng, n):
    from evloc_drake.scenarios.config import load_experiment, parse_experiment, variant_scenarios
    paths = _schema_paths()
    bases = _config_base_texts()
    t = Tally()
    documented = lambda e: isinstance(e, ConfigError)  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "fuzz.yaml"
        for k in range(n):
            r = rng.random()
            if r < 0.4:
                text = _random_document(rng, paths)
            elif r < 0.9:
                text = _mutate_text(rng, bases[rng.integers(len(bases))] if rng.random() < 0.3
                                    else _random_document(rng, paths))
            else:
                text = SPECIAL_SCALARS[rng.integers(len(SPECIAL_SCALARS))] + "\n"
            if k % 20 == 0:
                data = text.encode()
                if rng.random() < 0.5:
                    i = int(rng.integers(0, len(data) + 1))
                    data = data[:i] + bytes(rng.integers(128, 256, 2).astype(np.uint8)) + data[i:]
                f.write_bytes(data)
                fn = lambda: load_experiment(f)  # noqa: E731
            else:
                fn = lambda: parse_experiment(text)  # noqa: E731
            exp = t.run(fn, documented, lambda: _short(text))
            if exp is None:
                continue
            try:
                runs = variant_scenarios(exp)
            except ConfigError:
                continue
            why = "; ".join(w for w in (_scenario_implausible(sc) for _, sc in runs) if w)
            if why:
                t.add("implausible", f"{why} <- {_short(text)}")
    return t.result()


def fuzz_config_set(rng, n):
    from evloc_drake.scenarios.config import Scenario, apply_overrides
    types = dict(_schema_paths())
    paths = list(types)
    keys = paths + ["filter", "robot", "sensors", "robot[0].kind", "robot.x0[0]", "filter.Q[1]", "", ".",
                    "duration.", "..", "robot..kind", "robots[0].x0", "nosuch", "trigger.kind.x", "seed[",
                    "navigation.origin[0]", "filter[0]"]
    base = Scenario()
    t = Tally()
    documented = lambda e: isinstance(e, ConfigError)  # noqa: E731
    for _ in range(n):
        key = keys[rng.integers(len(keys))]
        if rng.random() < 0.1:
            key = _mutate_text(rng, key)[:60]
        value = _random_scalar(rng, types.get(key))
        if rng.random() < 0.2:
            value = _mutate_text(rng, value)[:200]
        item = f"{key}={value}" if rng.random() < 0.97 else key
        sc = t.run(lambda: apply_overrides(base, [item]), documented, lambda: _short(item))
        if sc is not None:
            why = _scenario_implausible(sc)
            if why:
                t.add("implausible", f"{why} <- {_short(item)}")
    return t.result()


# ============================================================================ cooperative message

_SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 1e30, -1e30, 3e38, 1e39, 1e300, -1e300,
                   1e4, 1e4 + 1, -1e4 - 1, 6.5, 1e8, 1e9, -1.0, 5e-324]


def _message_oracle(m, v, now):
    """'' when an accepted message is usable by a filter, else why not."""
    from evloc_drake.estimation.cooperative import time_align
    pose, P, vel = np.asarray(m.pose, float), np.asarray(m.P, float), np.asarray(m.v_global, float)
    vals = np.r_[pose, P.ravel(), vel, m.stamp, m.reply_time]
    if not np.all(np.isfinite(vals)):
        return "non-finite field"
    if np.any(np.abs(pose[:2]) > 1e4) or np.any(np.abs(vel[:2]) > 100.0):
        return f"pose {pose} / velocity {vel} beyond bounds"
    d = np.diag(P)
    if np.any(d < 0) or np.any(d > 1e12):
        return f"variance {d}"
    nz = d > 0
    if np.any(P[~nz] != 0):
        return "zero variance with a non-zero covariance"
    s = np.sqrt(d[nz])
    if len(s) and np.linalg.eigvalsh(P[np.ix_(nz, nz)] / np.outer(s, s))[0] < -1e-5:
        return f"covariance not PSD: eig {np.linalg.eigvalsh(P)}"
    shift = time_align(m.to_info(), now) - pose
    if not np.all(np.isfinite(shift)) or np.any(np.abs(shift[:2]) > 1e4):
        return f"time_align shift {shift}"
    if m.has_relative and not (math.isfinite(m.rho) and 0.0 <= m.rho <= 1e4 and abs(m.phi) < 1e4):
        return f"relative measurement rho={m.rho} phi={m.phi}"
    return ""


def fuzz_coop_message(rng, n):
    from evloc_drake.estimation import messages as mg
    t = Tally()
    senders = (2, 3)
    v = mg.MessageValidator(own_id=1, known=[1, 2, 3], detection_range=6.0, max_age=1.0)
    seq = {s: 1 for s in senders}
    refused_run = {s: 0 for s in senders}      # legitimate messages refused in a row
    now = 100.0

    def legit(s, seq_no, stamp):
        P = np.array([[0.04, 0.01, 0.0], [0.01, 0.03, 0.0], [0.0, 0.0, 0.01]])
        return mg.CoopMessage(mg.REPLY, s, 1, seq_no, stamp, np.array([1.0, 2.0, 0.3]), P,
                              np.array([0.1, 0.0, 0.01]), 2.0, 0.5, 0.01)

    f32 = [18 + 4 * k for k in range(13)] + [71, 75]     # offsets of the float32 fields (module docstring)

    def documented(e):
        return isinstance(e, ValueError) and not isinstance(e, UnicodeError)

    for k in range(n):
        now += 0.05
        s = senders[k % 2]
        seq[s] += 1                                           # the fuzzed message takes a fresh number
        r = rng.random()
        if r < 0.15:                                          # random bytes, sometimes a valid header
            b = bytearray(rng.integers(0, 256, mg.WIRE_SIZE if rng.random() < 0.8 else rng.integers(0, 120))
                          .astype(np.uint8).tobytes())
            if len(b) >= 2 and rng.random() < 0.5:
                b[0], b[1] = mg.VERSION, int(rng.integers(1, 4))
        elif r < 0.85:                                        # mutated valid message
            b = bytearray(mg.encode(legit(s, seq[s], now)))
            for _ in range(int(rng.integers(1, 4))):
                op = rng.integers(4)
                if op == 0:
                    b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
                elif op == 1:
                    b[int(rng.integers(len(b)))] = int(rng.integers(256))
                elif op == 2:                                 # a special float in a float32 slot
                    off = int(rng.choice(f32))
                    val = _SPECIAL_FLOATS[rng.integers(len(_SPECIAL_FLOATS))]
                    with np.errstate(over="ignore"):
                        b[off:off + 4] = np.float32(val).tobytes()
                else:                                         # the stamp (float64 at offset 10)
                    b[10:18] = np.float64(_SPECIAL_FLOATS[rng.integers(len(_SPECIAL_FLOATS))]).tobytes()
        else:                                                 # encode an extreme message (must not crash)
            kw = dict(pose=np.array([rng.choice(_SPECIAL_FLOATS), 0.0, 0.0]),
                      stamp=float(rng.choice(_SPECIAL_FLOATS)) if rng.random() < 0.5 else now,
                      seq=int(rng.integers(-2**40, 2**40)) if rng.random() < 0.3 else seq[s],
                      sender=int(rng.choice([s, 70000, -1])) if rng.random() < 0.2 else s)
            m0 = legit(s, seq[s], now)
            for key, val in kw.items():
                setattr(m0, key, val)
            enc = t.run(lambda: mg.encode(m0), documented, lambda: _short(kw))
            if enc is None:
                continue
            b = bytearray(enc)
            t.d["inputs"] -= 1                                # counted once (the encode) below as check
            t.d["accepted"] -= 1
        raw = bytes(b)
        res = t.run(lambda: v.check(raw, now), lambda e: False, lambda: raw.hex())
        if res is not None:
            reason, m = res
            if reason != mg.Reason.OK:                        # refused by the validator (counted by reason)
                t.d["accepted"] -= 1
                t.d["refused"] += 1
            else:
                # an accepted corrupted number may cost the sender's next resync_after - 1 messages
                if m.sender in refused_run:
                    refused_run[m.sender] = 0
                why = _message_oracle(m, v, now)
                if why:
                    t.add("implausible", f"{why} <- {raw.hex()}")
        # the sender's next legitimate message must be accepted (within the resync rule)
        seq[s] += 1
        r2, _ = v.check(mg.encode(legit(s, seq[s], now)), now)
        refused_run[s] = 0 if r2 == mg.Reason.OK else refused_run[s] + 1
        if refused_run[s] > v.resync_after:
            t.add("implausible", f"sender {s} locked out ({r2.name}) after {raw.hex()}")
            refused_run[s] = 0
    out = t.result()
    out["counts"] = {r.name: c for r, c in v.counts.items() if c}
    return out


# ============================================================================ MRCLAM files

def _mrclam_files(rng):
    """Text of a small synthetic MRCLAM data set (5 robots, 30 rows each)."""
    from evloc_drake.data.mrclam import ROBOT_IDS
    t0 = 1248444187.0
    files = {"Barcodes.dat": "# Subject # Barcode #\n" + "".join(f"{s}\t{b}\n" for s, b in
                                                                 zip(range(1, 21), range(5, 101, 5)))}
    files["Landmark_Groundtruth.dat"] = "# Subject x y sd_x sd_y\n" + "".join(
        f"{s}\t{rng.uniform(-2, 4):.4f}\t{rng.uniform(-3, 3):.4f}\t0.0001\t0.0001\n" for s in range(6, 21))
    for i in ROBOT_IDS:
        files[f"Robot{i}_Odometry.dat"] = "# Time v w\n" + "".join(
            f"{t0 + 0.02 * k:.3f}\t{0.1 + 0.01 * (k % 5):.3f}\t{-0.05 * (k % 3):.3f}\n" for k in range(30))
        files[f"Robot{i}_Groundtruth.dat"] = "# Time x y theta\n" + "".join(
            f"{t0 + 0.01 * k:.3f}\t{i + 0.001 * k:.4f}\t{0.5 * i:.4f}\t{0.01 * k:.4f}\n" for k in range(60))
        meas = "# Time Subject range bearing\n" + "".join(
            f"{t0 + 0.1 * k:.3f}\t{5 * (1 + (k + i) % 20)}\t{1.0 + 0.1 * k:.3f}\t{0.05 * k - 0.5:.3f}\n"
            for k in range(15))
        files[f"Robot{i}_Measurement.dat"] = meas
        files[f"Robot{i}_Measurement_x.dat"] = meas.replace("\t5\t", "\t1\t")
    return files


_NUMBER_SUBS = ["1e300", "-1e300", "nan", "inf", "-inf", "1_000", "0x10", "１２", "١٢", "1e999", "-0",
                "", "a", "1.2.3", "+", "--1", "1e-400", "9" * 50, "0", "-1", "1e5", "2e9", "0.000001"]


def _mutate_table(rng, text):
    lines = text.splitlines(True)
    for _ in range(int(rng.integers(1, 4))):
        op = rng.integers(8)
        k = int(rng.integers(len(lines))) if lines else 0
        if op <= 2 and lines:                                 # replace one number
            parts = lines[k].split()
            if parts:
                j = int(rng.integers(len(parts)))
                parts[j] = _NUMBER_SUBS[rng.integers(len(_NUMBER_SUBS))]
                lines[k] = "\t".join(parts) + "\n"
        elif op == 3 and lines:                               # drop a line
            del lines[k]
        elif op == 4 and lines:                               # duplicate a line
            lines.insert(k, lines[k])
        elif op == 5:                                         # truncate the file (possibly mid-line)
            s = "".join(lines)
            lines = [s[:int(rng.integers(0, len(s) + 1))]]
        elif op == 6 and lines:                               # swap two lines (time order)
            j = int(rng.integers(len(lines)))
            lines[k], lines[j] = lines[j], lines[k]
        elif lines:                                           # extra / missing column
            lines[k] = lines[k].rstrip("\n") + ("\t7\n" if rng.random() < 0.5 else "")
    return "".join(lines)


def _dataset_implausible(ds):
    bad = []
    for i, r in ds.robots.items():
        for name, a in (("odometry", r.odometry), ("groundtruth", r.groundtruth), ("measurements", r.measurements)):
            if a.size and not np.all(np.isfinite(a)):
                bad.append(f"robot {i} {name} non-finite")
        if r.odometry.size and (np.any(np.abs(r.odometry[:, 1]) > 5.0) or np.any(np.abs(r.odometry[:, 2]) > 20.0)):
            bad.append(f"robot {i} odometry v/w beyond 5 m/s / 20 rad/s")
        if r.groundtruth.size and np.any(np.abs(r.groundtruth[:, 1:3]) > 1e3):
            bad.append(f"robot {i} groundtruth beyond 1 km")
        if r.measurements.size and np.any((r.measurements[:, 2] < 0) | (r.measurements[:, 2] > 1e3)):
            bad.append(f"robot {i} range outside [0, 1 km]")
        for name, a in (("odometry", r.odometry), ("groundtruth", r.groundtruth), ("measurements", r.measurements)):
            if a.size and (np.any(a[:, 0] < 1e9) or np.any(a[:, 0] > 2e9)):
                bad.append(f"robot {i} {name} time outside the data set's epoch")
    if ds.landmarks.size and not np.all(np.isfinite(ds.landmarks)):
        bad.append("landmarks non-finite")
    return "; ".join(bad)


def fuzz_mrclam(rng, n):
    from evloc_drake.data.mrclam import load_mrclam
    t = Tally()
    files = _mrclam_files(np.random.default_rng(12345))
    names = sorted(files)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "MRCLAM_Dataset9"
        d.mkdir()
        for name, text in files.items():
            (d / name).write_text(text)

        def documented(e):
            if isinstance(e, (DataError, FileNotFoundError)):
                return True
            return type(e) is ValueError and str(d) in str(e)

        for _ in range(n):
            changed = [names[i] for i in rng.choice(len(names), size=int(rng.integers(1, 4)), replace=False)]
            desc = []
            for name in changed:
                data = _mutate_table(rng, files[name]).encode()
                if rng.random() < 0.1:                         # a byte that is not UTF-8, or a flipped bit
                    i = int(rng.integers(0, len(data) + 1))
                    data = data[:i] + bytes([int(rng.integers(128, 256))]) + data[i:]
                (d / name).write_bytes(data)
                desc.append((name, data))
            filtered = bool(rng.random() < 0.3)
            ds = t.run(lambda: load_mrclam(d, filtered=filtered), documented, lambda: _short(desc, 400))
            if ds is not None:
                why = _dataset_implausible(ds)
                if why:
                    t.add("implausible", f"{why} <- {_short(desc, 400)}")
            for name in changed:
                (d / name).write_text(files[name])
    return t.result()


# ============================================================================ rosbag

def fuzz_rosbag(rng, n):
    from evloc_drake.data import rosbag as rb
    if not rb.rosbags_available():
        return dict(inputs=0, crashes=0, implausible=0, hangs=0, skipped="rosbags not installed")
    spec = importlib.util.spec_from_file_location("_test_rosbag", HERE.parent / "tests" / "test_rosbag.py")
    t = Tally()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            good = mod.write_synthetic_bag(Path(tmp) / "src.bag", n_imu=20).read_bytes()
        except Exception as e:     # noqa: BLE001
            return dict(inputs=0, crashes=0, implausible=0, hangs=0, skipped=f"no synthetic bag: {e}")
        f = Path(tmp) / "fuzz.bag"
        for _ in range(n):
            b = bytearray(good)
            if rng.random() < 0.15:
                b = b[:int(rng.integers(0, len(b)))]
            else:
                for _ in range(int(rng.integers(1, 9))):
                    b[int(rng.integers(len(b)))] = int(rng.integers(256))
            f.write_bytes(bytes(b))
            d = t.run(lambda: rb.load_odom_imu_gps(f), lambda e: isinstance(e, rb.BagError), lambda: "mutated bag")
            if d is None:
                continue
            arrays = (d.odom_v, d.odom_w, d.odom_var_v, d.odom_var_w, d.imu_w, d.imu_var_w, d.imu_yaw,
                      d.imu_var_yaw, d.odom_t, d.imu_t)
            if not all(np.all(np.isfinite(a)) for a in arrays):
                t.add("implausible", "non-finite array")
            elif np.any(np.abs(d.imu_w) > rb.MAX_RATE) or np.any(np.abs(d.odom_v) > rb.MAX_SPEED):
                t.add("implausible", "rate or speed beyond bounds")
            else:
                try:
                    r = rb.fuse(d, "KF2s3m", timing=False)
                    if not np.all(np.isfinite(r["pose"])):
                        t.add("implausible", f"non-finite pose from a loaded bag ({d.dropped})")
                except Exception as e:     # noqa: BLE001
                    t.add("crashes", f"fuse: {type(e).__name__}: {e}")
    return t.result()


# ============================================================================ driver

TARGETS = {"config_yaml": fuzz_config_yaml, "config_set": fuzz_config_set, "coop_message": fuzz_coop_message,
           "mrclam": fuzz_mrclam, "rosbag": fuzz_rosbag}
#: inputs per target relative to --n (a rosbag load costs ~80 ms)
SCALE = {"rosbag": 1 / 50}


def bridge_targets():
    """``TARGETS`` of benchmarks/fuzz_bridge.py, if that module exists."""
    path = HERE / "fuzz_bridge.py"
    if not path.exists():
        return {}
    spec = importlib.util.spec_from_file_location("fuzz_bridge", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return dict(getattr(mod, "TARGETS", {}))


def run_targets(n, seed=0, only=None, include_bridge=True, progress=False):
    targets = dict(TARGETS)
    if include_bridge:
        targets.update({k: v for k, v in bridge_targets().items() if k not in targets})
    rows = {}
    for idx, (name, fn) in enumerate(targets.items()):
        if only and name not in only:
            continue
        m = max(1, int(round(n * SCALE.get(name, 1.0))))
        rng = np.random.default_rng([seed, idx])
        t0 = time.perf_counter()
        try:
            res = fn(rng, m)
        except Exception:       # noqa: BLE001 - a target that itself dies is a crash of the harness
            res = dict(inputs=0, crashes=1, implausible=0, hangs=0,
                       examples={"crashes": [traceback.format_exc(limit=3)]})
        res["seconds"] = time.perf_counter() - t0
        rows[name] = res
        if progress:
            print(f"{name}: {res.get('inputs', 0)} inputs, {res.get('crashes', 0)} crashes, "
                  f"{res.get('implausible', 0)} implausible, {res.get('hangs', 0)} hangs "
                  f"({res['seconds']:.0f} s)", file=sys.stderr, flush=True)
    return rows


def format_table(rows):
    head = f"{'target':<22} {'inputs':>8} {'crashes':>8} {'implausible':>12} {'hangs':>6} {'refused':>8} " \
           f"{'accepted':>9} {'s':>7}"
    out = [head, "-" * len(head)]
    for name, r in rows.items():
        out.append(f"{name:<22} {r.get('inputs', 0):>8} {r.get('crashes', 0):>8} {r.get('implausible', 0):>12} "
                   f"{r.get('hangs', 0):>6} {str(r.get('refused', '-')):>8} {str(r.get('accepted', '-')):>9} "
                   f"{r.get('seconds', 0.0):>7.1f}" + (f"  ({r['skipped']})" if r.get("skipped") else ""))
    return "\n".join(out)


def main(argv=None):
    ap = OneLineArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000, help="inputs per target (rosbag: n/50)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", default=None, help="run only these targets")
    ap.add_argument("--examples", type=int, default=3, help="failure examples printed per kind")
    a = ap.parse_args(argv)
    if a.n < 1 or a.examples < 0:
        ap.error(f"--n {a.n} and --examples {a.examples}: need --n >= 1 and --examples >= 0")
    rows = run_targets(a.n, a.seed, a.only, progress=True)
    print(format_table(rows))
    for name, r in rows.items():
        for kind, ex in (r.get("examples") or {}).items():
            for e in ex[:a.examples]:
                print(f"  {name} {kind}: {e}")
        if r.get("counts"):
            print(f"  {name} refusals by reason: {r['counts']}")
    bad = sum(r.get("crashes", 0) + r.get("implausible", 0) + r.get("hangs", 0) for r in rows.values())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
