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
