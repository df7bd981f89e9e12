"""Wire format, validation reason codes and counters of the cooperative messages."""

import math
import struct

import numpy as np
import pytest

from evloc_drake.estimation import messages as mg


def _msg(**kw):
    d = dict(kind=mg.REPLY, sender=2, receiver=1, seq=5, stamp=10.0,
             pose=np.array([1.5, -2.25, 0.75]),
             P=np.array([[0.04, 0.01, 0.002], [0.01, 0.03, -0.001], [0.002, -0.001, 0.01]]),
             v_global=np.array([0.1, -0.2, 0.05]), rho=2.5, phi=-0.5, reply_time=0.012)
    d.update(kw)
    return mg.CoopMessage(**d)


def test_wire_size_is_real_and_counted_field_by_field():
    # 1+1+2+2+4 header, 8 stamp, 4 reply, 3*4 pose, 6*4 cov, 3*4 vel, 1 flag, 2*4 rel
    assert mg.WIRE_SIZE == 1 + 1 + 2 + 2 + 4 + 8 + 4 + 12 + 24 + 12 + 1 + 8 == 79
    assert len(mg.encode(_msg())) == mg.WIRE_SIZE


def test_roundtrip_float32_precision():
    m = _msg()
    d = mg.decode(mg.encode(m))
    assert (d.kind, d.sender, d.receiver, d.seq) == (m.kind, m.sender, m.receiver, m.seq)
    assert d.stamp == m.stamp  # float64
    assert d.pose == pytest.approx(m.pose, abs=1e-6)
    assert d.P == pytest.approx(m.P, abs=1e-8)
    assert np.allclose(d.P, d.P.T)
    assert d.v_global == pytest.approx(m.v_global, abs=1e-7)
    assert (d.rho, d.phi) == pytest.approx((2.5, -0.5))
    assert d.reply_time == pytest.approx(0.012, abs=1e-8)
    # without a relative measurement the flag is clear and decode gives NaN
    d2 = mg.decode(mg.encode(_msg(rho=math.nan, phi=math.nan)))
    assert not d2.has_relative and math.isnan(d2.rho)
    info = d.to_info()
    assert info.sender == 2 and info.sees_us and info.pose == pytest.approx(d.pose)


def test_decode_rejects_bad_bytes():
    b = mg.encode(_msg())
    with pytest.raises(ValueError):
        mg.decode(b[:-1])
    bad = bytearray(b)
    bad[0] = 99  # version
    with pytest.raises(ValueError):
        mg.decode(bytes(bad))


def _validator():
    return mg.MessageValidator(own_id=1, known=[1, 2, 3], detection_range={2: 3.0, 3: 1.0}, max_age=1.0)


def test_each_refusal_reason_is_returned_and_counted_and_robot_continues():
    v = _validator()
    now = 10.2
    assert v.check(mg.encode(_msg()), now)[0] == mg.Reason.OK
    cases = [
        (b"\x00" * 10, mg.Reason.BAD_FORMAT),
        (mg.encode(_msg(seq=6, pose=np.array([np.nan, 0.0, 0.0]))), mg.Reason.NAN),
        (_msg(seq=6, v_global=np.array([0.0, np.inf, 0.0])), mg.Reason.NAN),
        (mg.encode(_msg(seq=6, sender=9)), mg.Reason.UNKNOWN_SENDER),
        (mg.encode(_msg(seq=6, sender=1)), mg.Reason.UNKNOWN_SENDER),  # ourselves
        (mg.encode(_msg(seq=6, receiver=3)), mg.Reason.WRONG_RECEIVER),
        (mg.encode(_msg(seq=5)), mg.Reason.DUPLICATE),
        (mg.encode(_msg(seq=4)), mg.Reason.STALE),
        (mg.encode(_msg(seq=6, stamp=8.0)), mg.Reason.STALE),        # 2.2 s old > max_age
        (mg.encode(_msg(seq=6, P=-np.eye(3))), mg.Reason.BAD_COVARIANCE),
        (mg.encode(_msg(seq=6, P=np.array([[1, 2, 0], [2, 1, 0], [0, 0, 1.0]]))), mg.Reason.BAD_COVARIANCE),
        (mg.encode(_msg(seq=6, rho=3.5)), mg.Reason.OUT_OF_RANGE),    # beyond D_r of robot 2
        (mg.encode(_msg(seq=1, sender=3, rho=1.2)), mg.Reason.OUT_OF_RANGE),
    ]
    for raw, want in cases:
        r, m = v.check(raw, now)
        assert r == want, (want, r)
        assert m is None
    assert v.refused == len(cases)
    assert v.counts[mg.Reason.NAN] == 2 and v.counts[mg.Reason.STALE] == 2
    # a refused message does not advance the sequence: the next good one is accepted
    r, m = v.check(mg.encode(_msg(seq=6)), now)
    assert r == mg.Reason.OK and m.seq == 6
    assert v.counts[mg.Reason.OK] == 2


def test_message_log_counts_sent_plus_received():
    log = mg.MessageLog([1, 2, 3])
    log.tx(0.0, 1, 2, mg.REQUEST); log.rx(0.0, 2, 1, mg.REQUEST)
    log.tx(0.0, 2, 1, mg.REPLY); log.rx(0.0, 1, 2, mg.REPLY)
    log.tx(1.0, 1, 3, mg.REQUEST)  # lost: never received
    log.lost += 1
    assert log.messages(1) == 3 and log.messages(2) == 2 and log.messages(3) == 0
    assert log.total_messages == 5 and log.unique_sent == 3
    assert log.total_bytes == 3 * mg.WIRE_SIZE
    assert [e.direction for e in log.entries] == ["tx", "rx", "tx", "rx", "tx"]
    assert log.entries[1].peer == 1 and log.entries[1].t == 0.0


# --------------------------------------------------------------------------- issue 10: nothing bad gets in

def _ok_stream(v, start_seq, n, now=10.2, sender=2):
    return [v.check(mg.encode(_msg(seq=(start_seq + k) & 0xFFFFFFFF, sender=sender)), now)[0] for k in range(n)]


def test_indefinite_covariance_with_one_huge_entry_is_refused():
    # eigenvalues {1e30, 3, -1}: the old tolerance, relative to the trace (1e21), let it through
    P = np.array([[1e30, 0.0, 0.0], [0.0, 1.0, 2.0], [0.0, 2.0, 1.0]])
    assert np.linalg.eigvalsh(P)[0] < -0.5
    v = mg.MessageValidator(1, [1, 2], max_variance=math.inf)
    assert v.check(_msg(P=P), 10.2)[0] == mg.Reason.BAD_COVARIANCE
    # the same indefinite block at a normal scale, a tiny scale, and in float32 on the wire
    for s in (1.0, 1e-12):
        assert v.check(mg.encode(_msg(P=s * np.array([[1, 0, 0], [0, 1, 2], [0, 2, 1.0]]))), 10.2)[0] == \
            mg.Reason.BAD_COVARIANCE
    # PSD matrices pass, including a singular one and a float32-rounded strongly correlated one
    L = np.array([[0.2, 0, 0], [0.19999, 0.001, 0], [0.05, 0.02, 0.1]])
    for k, P_ok in enumerate((np.diag([0.04, 0.0, 0.01]), L @ L.T, np.diag([1e-12, 1e-12, 1e-12]))):
        assert v.check(mg.encode(_msg(seq=10 + k, P=P_ok)), 10.2)[0] == mg.Reason.OK
    assert v.counts[mg.Reason.BAD_COVARIANCE] == 3


def test_huge_variance_is_refused_by_default():
    v = _validator()
    assert v.check(mg.encode(_msg(P=np.diag([1e30, 1.0, 1.0]))), 10.2)[0] == mg.Reason.BAD_COVARIANCE


@pytest.mark.parametrize("field, value", [
    ("pose", np.array([3e38, 0.0, 0.0])),            # accepted before
    ("pose", np.array([0.0, -2e4, 0.0])),            # beyond the 1e4 m default bound
    ("pose", np.array([0.0, 0.0, 1e30])),
    ("v_global", np.array([1e20, 0.0, 0.0])),
    ("reply_time", -1.0),
    ("reply_time", 1e30),
    ("phi", 1e30),
])
def test_finite_but_implausible_fields_are_refused(field, value):
    v = _validator()
    r, m = v.check(mg.encode(_msg(**{field: value})), 10.2)
    assert r == mg.Reason.IMPLAUSIBLE and m is None
    assert v.counts[mg.Reason.IMPLAUSIBLE] == 1


def test_position_bound_is_configurable():
    v = mg.MessageValidator(1, [1, 2], max_position=100.0)
    assert v.check(mg.encode(_msg(pose=np.array([150.0, 0, 0]))), 10.2)[0] == mg.Reason.IMPLAUSIBLE
    assert v.check(mg.encode(_msg(pose=np.array([50.0, 0, 0]))), 10.2)[0] == mg.Reason.OK


def test_stamps_outside_the_window_of_now_are_refused_and_time_align_stays_sane():
    from evloc_drake.estimation.cooperative import time_align
    v = mg.MessageValidator(1, [1, 2])                      # max_age = inf (as the MRCLAM replay)
    for seq, stamp, want in ((1, 1e300, mg.Reason.FUTURE_STAMP), (2, -1e300, mg.Reason.STALE),
                             (3, 10.2 + 5.0, mg.Reason.FUTURE_STAMP), (4, 10.2 - 1e5, mg.Reason.STALE)):
        assert v.check(mg.encode(_msg(seq=seq, stamp=stamp)), 10.2)[0] == want
    r, m = v.check(mg.encode(_msg(seq=5, stamp=10.0)), 10.2)
    assert r == mg.Reason.OK
    assert np.allclose(time_align(m.to_info(), 10.2), m.pose + m.v_global * 0.2, atol=1e-6)
    # any accepted stamp keeps the shift within max_speed * stamp_window
    r, m = v.check(mg.encode(_msg(seq=6, stamp=10.2 - v.stamp_window + 1.0)), 10.2)
    assert r == mg.Reason.OK
    shift = time_align(m.to_info(), 10.2) - m.pose
    assert np.all(np.isfinite(shift)) and np.all(np.abs(shift) <= v.max_speed * v.stamp_window)


def test_sequence_bit_31_flip_does_not_lock_out_the_sender():
    v = _validator()
    assert _ok_stream(v, 5, 1) == [mg.Reason.OK]
    r, _ = v.check(mg.encode(_msg(seq=6 ^ (1 << 31))), 10.2)
    assert r == mg.Reason.SEQ_JUMP                  # was accepted, and then 1000 of 1000 good ones STALE
    out = _ok_stream(v, 6, 1000)
    assert out.count(mg.Reason.OK) == 1000
    assert v.counts[mg.Reason.SEQ_JUMP] == 1 and v.counts[mg.Reason.STALE] == 0


def test_sequence_wraps_around_2_32():
    v = _validator()
    out = _ok_stream(v, 2**32 - 3, 8)               # ..., 2^32-1, 0, 1, ...
    assert out == [mg.Reason.OK] * 8
    assert v.check(mg.encode(_msg(seq=2**32 - 1)), 10.2)[0] == mg.Reason.STALE   # behind, across the wrap


def test_corrupted_first_seq_and_sender_restart_resynchronise_after_a_few_messages():
    v = _validator()
    assert v.check(mg.encode(_msg(seq=7 ^ (1 << 31))), 10.2)[0] == mg.Reason.OK  # nothing to compare with
    out = _ok_stream(v, 8, 100)
    assert out[:v.resync_after - 1] == [mg.Reason.SEQ_JUMP] * (v.resync_after - 1)
    assert out[v.resync_after - 1:] == [mg.Reason.OK] * (100 - v.resync_after + 1)
    # a restarted sender (seq back to 1) is behind: refused as stale until resync_after in a row
    out = _ok_stream(v, 1, 10)
    assert out.count(mg.Reason.STALE) == v.resync_after - 1 and out[-1] == mg.Reason.OK
    # an isolated old or far-ahead message never resynchronises
    last = v.last_seq[2]
    for s in (last - 5, last + 2**24, last - 7):
        assert v.check(mg.encode(_msg(seq=s)), 10.2)[0] in (mg.Reason.STALE, mg.Reason.SEQ_JUMP)
    assert v.check(mg.encode(_msg(seq=last + 1)), 10.2)[0] == mg.Reason.OK


@pytest.mark.parametrize("kw", [dict(pose=np.array([1e39, 0.0, 0.0])),
                                dict(P=np.diag([1e39, 1.0, 1.0])), dict(sender=70000), dict(kind=300),
                                dict(pose=np.zeros(2)), dict(P=np.eye(2))])
def test_encode_raises_value_error_for_values_the_wire_cannot_carry(kw):
    with pytest.raises(ValueError):           # was OverflowError / struct.error
        mg.encode(_msg(**kw))


def test_every_refusal_is_counted_by_reason():
    v = _validator()
    rng = np.random.default_rng(3)
    good = bytearray(mg.encode(_msg()))
    for _ in range(3000):
        b = bytearray(good)
        for i in rng.integers(0, len(b), rng.integers(1, 4)):
            b[i] = rng.integers(0, 256)
        r, m = v.check(bytes(b), 10.2)
        if r == mg.Reason.OK:
            assert np.all(np.isfinite(m.pose)) and np.all(np.abs(m.pose) <= v.max_position)
            assert np.all(np.linalg.eigvalsh(m.P) >= -1e-6 * np.max(np.diag(m.P)))
    assert sum(v.counts.values()) == 3000 and v.refused == 3000 - v.counts[mg.Reason.OK]
