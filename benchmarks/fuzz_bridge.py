"""Fuzz the bridge's inputs in-process, through the project's own decoders and gates.

    python benchmarks/fuzz_bridge.py [--n N] [--seed S] [--only NAME ...]

``TARGETS`` maps a target name to ``fn(rng, n) -> dict(inputs=, crashes=, implausible=, hangs=)``
(``benchmarks/fuzz.py`` imports it). Targets: every CAN message of ``hil/nxt.dbc`` (frame check,
then the adapter that turns it into what the filter fuses: encoder speeds, the global pose reply),
MAVLink GPS fixes and set-points (parsed from mutated bytes, then the plausibility gate), and the
ASC and tlog replay readers. Half of the inputs are random, half are mutations of valid ones
(bit flips, extreme values, NaN/inf, truncation, extension).

* ``crashes``: an exception escaped the project's function (the readers and gates must count and
  drop, never raise);
* ``implausible``: a value the filter would fuse that is non-finite or physically implausible
  (beyond the DBC range, the robot's maximum speed, the GPS gate's limits, a reply nobody asked
  for, R <= 0);
* ``hangs``: one input took longer than ``HANG_S``;
* ``accepted`` (extra): inputs of which something got through the gates (the rest were refused).
"""
from __future__ import annotations

import math
import os
import struct
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import can  # noqa: E402
import numpy as np  # noqa: E402

from evloc_drake.bridge import can as C  # noqa: E402
from evloc_drake.bridge import mavlink as M  # noqa: E402
from evloc_drake.bridge import nxt as N  # noqa: E402

HANG_S = 1.0
DBC = C.load_dbc()
DATUM = M.DEFAULT_DATUM
_EXTREMES = (0, 1, 0x7F, 0x80, 0xFF)


def _result():
    return {"inputs": 0, "crashes": 0, "implausible": 0, "hangs": 0, "accepted": 0}


def _run(res, fn):
    """Call ``fn()`` once as one input: count crashes and hangs. ``fn`` returns None when the
    input was refused, else whether what got through is implausible."""
    res["inputs"] += 1
    t0 = time.perf_counter()
    try:
        verdict = fn()
        if verdict is not None:
            res["accepted"] += 1
        if verdict:
            res["implausible"] += 1
    except Exception:
        res["crashes"] += 1
    if time.perf_counter() - t0 > HANG_S:
        res["hangs"] += 1


def _mutate(rng, data: bytes, max_len: int | None = None) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 6))
        if op == 0 and b:                                       # bit flip
            i = int(rng.integers(0, len(b)))
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and b:                                     # extreme byte
            b[int(rng.integers(0, len(b)))] = _EXTREMES[int(rng.integers(0, len(_EXTREMES)))]
        elif op == 2 and b:                                     # truncate
            del b[int(rng.integers(0, len(b))):]
        elif op == 3:                                           # extend
            b += bytes(rng.integers(0, 256, int(rng.integers(1, 4)), dtype=np.uint8))
        elif op == 4 and b:                                     # random byte
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        elif op == 5 and len(b) > 1:                            # swap two bytes
            i, j = rng.integers(0, len(b), 2)
            b[i], b[j] = b[j], b[i]
    if max_len is not None:
        del b[max_len:]
    return bytes(b)


def _valid_signals(rng, msg):
    d = {}
    for s in msg.signals:
        lo = s.minimum if s.minimum is not None else 0
        hi = s.maximum if s.maximum is not None else 1
        d[s.name] = float(rng.uniform(lo, hi)) if s.scale != 1 else int(rng.integers(int(lo), int(hi) + 1))
    return d


# ---------------------------------------------------------------------------------------------
# CAN
# ---------------------------------------------------------------------------------------------

def _can_frame(rng, msg, stamp_ms):
    """A random or mutated frame of ``msg``."""
    kind = rng.random()
    if kind < 0.5:
        d = _valid_signals(rng, msg)
        if "T_MS" in d:
            d["T_MS"] = stamp_ms % 65536
        data = msg.encode(d, strict=False)
        if rng.random() < 0.8:
            data = _mutate(rng, data, 8)
    else:
        data = bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8))
    return can.Message(arbitration_id=msg.frame_id, data=data,
                       is_extended_id=bool(rng.random() < 0.05),
                       is_remote_frame=bool(rng.random() < 0.02))


def _implausible_signals(msg, d) -> bool:
    for s in msg.signals:
        v = d[s.name]
        if not math.isfinite(v) or (s.minimum is not None and v < s.minimum) \
                or (s.maximum is not None and v > s.maximum):
            return True
    return False


def can_target(name):
    """Frames of DBC message ``name`` through ``can.check_frame``; ENCODERS frames then through
    the adapter's encoder gate, GLOBAL_POSE_REPLY(+META) through the link's reply check."""
    msg = DBC.get_message_by_name(name)
    ranges = [(s.name, s.minimum, s.maximum) for s in msg.signals]
    stamp = "T_MS" if "T_MS" in [s.name for s in msg.signals] else None
    gap = C.RESTART_GAP_S / 0.001
    limit_speed = N.ENCODER_SPEED_MARGIN * 0.1276 * 100 * 0.028 * 1.000001

    def fn(rng, n):
        res = _result()
        x = C.SubState(np.zeros(len(C.SubState.get_fields())))
        prev = {}
        for k in range(n):
            m = _can_frame(rng, msg, 50 * k + int(rng.integers(-3, 4)))

            def one():
                if m.is_extended_id:     # the interface routes these by (id, extended): unknown id
                    return None
                d = C.check_frame(msg, ranges, m, x, stamp, gap)
                if d is None:
                    return None
                if _implausible_signals(msg, d):
                    return True
                if name in ("ENCODERS", "ENCODERS_ACK") and prev:
                    a, b = ("ENC_L", "ENC_R") if name == "ENCODERS" else ("ENC_REAR", "ENC_FRONT")
                    dt = C.stamp_diff(d["T_MS"], prev["T_MS"]) * 1e-3
                    sp = None
                    if 0 < dt <= 0.15:
                        sp = N.encoder_wheel_speeds(d[a] - prev[a], d[b] - prev[b], dt, 0.028,
                                                    N.max_encoder_step(dt))
                    prev.update(d)
                    return sp is not None and not all(
                        math.isfinite(v) and abs(v) <= limit_speed for v in sp)
                if name == "GLOBAL_POSE_REPLY_META":
                    pose = [rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0, d["REPLY_SEQ"]]
                    req = int(d["REPLY_SEQ"]) if rng.random() < 0.5 else int(rng.integers(0, 256))
                    out = bool(rng.random() < 0.5)
                    meta = [d["REPLY_SEQ"], d["N_SAT"], d["T_CAM"], d["SIGMA_XY"], d["SIGMA_THETA"]]
                    reason, r = N.check_global_reply(pose, meta, out, req)
                    if reason is not None:
                        return None
                    return (not out or req != int(d["REPLY_SEQ"]) or r["R_xy"] <= 0
                            or r["R_tt"] <= 0 or not math.isfinite(r["R_xy"]))
                prev.update(d)
                return False
            _run(res, one)
        return res
    return fn


# ---------------------------------------------------------------------------------------------
# MAVLink
# ---------------------------------------------------------------------------------------------

_MAV = M.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def _rand_float(rng, scale):
    r = rng.random()
    if r < 0.05:
        return [math.nan, math.inf, -math.inf, 3e38, -3e38][int(rng.integers(0, 5))]
    return float(rng.normal(0, scale))


def _gps_packet(rng, t_us):
    lat0, lon0 = int(DATUM.lat_deg * 1e7), int(DATUM.lon_deg * 1e7)
    kind = int(rng.integers(0, 3))
    near = rng.random() < 0.7
    la = lat0 + int(rng.normal(0, 30)) if near else int(rng.integers(-2**31, 2**31))
    lo = lon0 + int(rng.normal(0, 30)) if near else int(rng.integers(-2**31, 2**31))
    fix = int(rng.integers(0, 7))
    yaw = int(rng.integers(0, 65536))
    nsat = int(rng.integers(0, 256))
    if kind == 0:
        m = _MAV.gps_raw_int_encode(t_us, fix, la, lo, int(rng.integers(-2**31, 2**31)),
                                    int(rng.integers(0, 65536)), 65535, 0, 65535, nsat,
                                    h_acc=int(rng.integers(0, 2**32)), yaw=yaw)
    elif kind == 1:
        m = _MAV.gps_input_encode(t_us, 0, int(rng.integers(0, 256)), 0, 0, fix, la, lo,
                                  _rand_float(rng, 50), _rand_float(rng, 3), _rand_float(rng, 3),
                                  0, 0, 0, 0, _rand_float(rng, 3), 0, nsat, yaw=yaw)
    else:
        m = _MAV.hil_gps_encode(t_us, fix, la, lo, int(rng.integers(-2**31, 2**31)),
                                int(rng.integers(0, 65536)), 65535, 0, 0, 0, 0, 65535, nsat,
                                yaw=yaw)
    buf = m.pack(_MAV)
    return _mutate(rng, buf) if rng.random() < 0.3 else buf


def _parse(buf):
    p = M.mavlink.MAVLink(None)
    p.robust_parsing = True
    return p.parse_buffer(buf) or []


def mavlink_gps(rng, n):
    """GPS_RAW_INT / GPS_INPUT / HIL_GPS bytes -> pymavlink -> gps_measurement -> check_gps_fix;
    implausible: an accepted fix with a non-finite pose or R, outside the gate's limits, or
    farther from the last accepted one than the gate allows."""
    res = _result()
    lim = M.GpsLimits(max_speed=0.54)
    track = M._GpsTrack(np.zeros(len(M._GpsTrack.get_fields())))
    t = 0.0
    for k in range(n):
        t += 0.2
        buf = _gps_packet(rng, 1_000_000 + 200_000 * k)

        def one():
            bad = None
            for m in _parse(buf):
                if m.get_type() not in M.GPS_TYPES:
                    continue
                g = M.gps_measurement(m, DATUM)
                last = (track.last_x, track.last_y, track.last_t, track.last_sigma, track.has_last)
                if M.check_gps_fix(g, t, track, lim, DATUM) is not None:
                    continue
                resync = track.cand_run < 0
                track.cand_run = 0.0
                bad = bool(bad)
                vals = (g["x"], g["y"], g["theta"], g["sigma_h"])
                bad |= not all(math.isfinite(v) for v in vals)
                bad |= math.hypot(g["x"], g["y"]) > lim.max_datum_distance
                bad |= not lim.min_sigma <= g["sigma_h"] <= lim.max_sigma
                bad |= abs(g["alt"] - DATUM.alt_m) > lim.max_alt_offset
                if last[4] and not resync:
                    allow = lim.max_speed * (t - last[2]) + lim.n_sigma * math.hypot(
                        g["sigma_h"], last[3])
                    bad |= math.hypot(g["x"] - last[0], g["y"] - last[1]) > allow + 1e-9
            return bad
        _run(res, one)
    return res


def _setpoint_packet(rng):
    frame = int(rng.choice([1, 8, 9, 12, 0, 7, 255]))
    mask = int(rng.integers(0, 65536))
    vals = [_rand_float(rng, 5) for _ in range(11)]
    m = _MAV.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *vals)
    buf = m.pack(_MAV)
    return _mutate(rng, buf) if rng.random() < 0.3 else buf


def mavlink_setpoint(rng, n):
    """SET_POSITION_TARGET_LOCAL_NED bytes -> pymavlink -> parse_setpoint -> the follower's
    reference; implausible: an accepted set-point with a non-finite field."""
    res = _result()
    frames = M.MavlinkSetpointSubscriber.BODY_FRAMES
    from evloc_drake.models import differential as D
    for _ in range(n):
        buf = _setpoint_packet(rng)

        def one():
            bad = None
            for m in _parse(buf):
                if m.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                    continue
                verdict, f = M.parse_setpoint(m, DATUM, frames)
                if verdict != "ok":
                    continue
                bad = bool(bad)
                bad |= not all(math.isfinite(v) for v in f.values())
                if "v" in f:
                    bad |= not all(math.isfinite(v) for v in D.body_to_wheels(f["v"], f["w"], 0.148))
            return bad
        _run(res, one)
    return res


# ---------------------------------------------------------------------------------------------
# replay readers
# ---------------------------------------------------------------------------------------------

def _asc_lines(rng):
    lines = ["date Wed Dec 16 01:22:12.54 2026", "base hex  timestamps absolute",
             "Begin Triggerblock Thu Jan 01 00:00:00.0 1970", " 0.000000 Start of measurement"]
    for k in range(8):
        t = 0.05 * k
        data = " ".join(f"{b:02X}" for b in rng.integers(0, 256, 8))
        ident = f"{int(rng.integers(0, 0x800)):X}" + ("x" if rng.random() < 0.1 else "")
        ln = f" {t:.6f} 1  {ident:<15} Rx   d 8 {data}"
        if rng.random() < 0.5:
            ln = _mutate(rng, ln.encode()).decode("latin-1")
        lines.append(ln)
    lines.append("End TriggerBlock")
    if rng.random() < 0.3:
        return [bytes(rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8))
                for _ in range(6)]
    return lines


def asc_reader(rng, n):
    """Mutated ASC logs (8 frames each) -> can.parse_asc_lines; implausible: a frame handed out
    with a non-finite time, a DLC above 8 or data not matching its DLC."""
    res = _result()
    for _ in range(n):
        lines = _asc_lines(rng)

        def one():
            msgs, _drops = C.parse_asc_lines(lines)
            if not msgs:
                return None
            return any(not math.isfinite(m.timestamp) or m.dlc > 8
                       or (not m.is_remote_frame and not m.is_error_frame and len(m.data) != m.dlc)
                       for m in msgs)
        _run(res, one)
    return res


def _tlog(rng):
    t0 = 1_700_000_000_000_000
    buf = bytearray(struct.pack(">Q", t0) + _MAV.heartbeat_encode(10, 8, 0, 0, 0).pack(_MAV))
    for k in range(5):
        m = _MAV.gps_raw_int_encode(k, 3, 413851000, 21734000, 12000, 100, 65535, 0, 65535, 9)
        buf += struct.pack(">Q", t0 + 200_000 * (k + 1)) + m.pack(_MAV)
    r = rng.random()
    if r < 0.2:
        return bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8))
    return _mutate(rng, bytes(buf)) if r < 0.9 else bytes(buf)


def tlog_reader(rng, n):
    """Mutated tlogs (a marker + 5 fixes) -> mavlink.parse_tlog_bytes; implausible: a record
    handed out as something pymavlink could not decode (BAD_DATA / UNKNOWN_)."""
    res = _result()
    for _ in range(n):
        data = _tlog(rng)

        def one():
            recs, _drops, _t0 = M.parse_tlog_bytes(data)
            if not recs:
                return None
            return any(m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN_")
                       for _, m in recs)
        _run(res, one)
    return res


TARGETS = {f"can_{m.name}": can_target(m.name) for m in DBC.messages}
TARGETS.update(mavlink_gps=mavlink_gps, mavlink_setpoint=mavlink_setpoint, asc_reader=asc_reader,
               tlog_reader=tlog_reader)


def main(argv=None) -> int:
    from evloc_drake.validation import OneLineArgumentParser
    ap = OneLineArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="inputs per target (default 100000)")
    ap.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    ap.add_argument("--only", nargs="*", default=None, help="target names (default: all)")
    ns = ap.parse_args(argv)
    names = ns.only or list(TARGETS)
    print(f"{'target':32s} {'inputs':>8s} {'accepted':>9s} {'crashes':>8s} {'implausible':>12s} "
          f"{'hangs':>6s} {'s':>7s}")
    bad = 0
    for i, name in enumerate(names):
        rng = np.random.default_rng([ns.seed, i])
        t0 = time.perf_counter()
        r = TARGETS[name](rng, ns.n)
        dt = time.perf_counter() - t0
        bad += r["crashes"] + r["implausible"] + r["hangs"]
        print(f"{name:32s} {r['inputs']:8d} {r['accepted']:9d} {r['crashes']:8d} {r['implausible']:12d} "
              f"{r['hangs']:6d} {dt:7.1f}", flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
