"""Timing model of a global request (models/request_timing.py) and the meaning of (8.1)/(8.2)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation import delay
from evloc_drake.models.request_timing import (PoseHistory, age_at_reception, camera_request,
                                               capture_after_request, gps_request, thesis_age,
                                               thesis_capture_after_request)


def test_latest_protocol_picks_the_newest_processed_frame():
    # request reaches the server at 1.0 s; frames every 1/30 s take 50 ms: frame 28 (0.9333 s) is the
    # newest finished by then (28/30 + 0.05 = 0.9833 <= 1.0; 29/30 + 0.05 = 1.0167 > 1.0)
    r = camera_request(0.9, 0.1, 0.1, fps=30.0, T_cam=0.05, protocol="latest")
    assert r.t_srv == pytest.approx(1.0)
    assert r.t_cap == pytest.approx(28 / 30)
    assert r.T_ss == pytest.approx(0.2)                  # = 2 d: processing is not in the round trip
    assert r.T_hold == 0.0
    assert r.T_age == pytest.approx(1.0 - 28 / 30)
    assert r.t_cap < r.t_req + r.d_up                    # the frame predates the request's arrival


def test_thesis_formulas_are_exact_when_the_server_captures_on_request():
    # on_request with t_srv on a frame instant: T_ss = 2 d + T_cam, the review note's condition
    d, T_cam = 0.1, 0.05
    r = camera_request(1.0 - d, d, d, fps=30.0, T_cam=T_cam, protocol="on_request")
    assert r.t_cap == pytest.approx(1.0)
    assert r.T_ss == pytest.approx(2 * d + T_cam)
    assert thesis_age(T_cam, r.T_ss) == pytest.approx(r.age, abs=1e-12)
    assert thesis_capture_after_request(T_cam, r.T_ss) == pytest.approx(r.t_cap - r.t_req, abs=1e-12)
    # and they are the library's (8.1)/(8.2) intervals
    assert delay.delay_interval(T_cam, r.T_ss) == thesis_age(T_cam, r.T_ss)
    assert delay.simplified_delay_interval(T_cam, r.T_ss) == thesis_capture_after_request(T_cam, r.T_ss)


def test_thesis_formulas_under_the_latest_protocol_are_off_by_half_T_cam_plus_the_wait():
    d, T_cam = 0.1, 0.05
    r = camera_request(0.9, d, d, fps=30.0, T_cam=T_cam, protocol="latest")
    w = r.T_age - T_cam                                  # time the result waited at the server
    assert 0.0 <= w < 1 / 30
    assert r.age - thesis_age(T_cam, r.T_ss) == pytest.approx(0.5 * T_cam + w, abs=1e-12)
    assert thesis_capture_after_request(T_cam, r.T_ss) - (r.t_cap - r.t_req) == pytest.approx(0.5 * T_cam + w,
                                                                                              abs=1e-12)


@pytest.mark.parametrize("protocol", ["latest", "on_request"])
@pytest.mark.parametrize("t_req", [0.9, 3.217, 10.05])
def test_general_form_is_exact_for_both_protocols_on_a_symmetric_link(protocol, t_req):
    r = camera_request(t_req, 0.137, 0.137, fps=30.0, T_cam=0.047, protocol=protocol)
    assert age_at_reception(r.T_ss, r.T_age, r.T_hold) == pytest.approx(r.age, abs=1e-12)
    assert capture_after_request(r.T_ss, r.T_age, r.T_hold) == pytest.approx(r.t_cap - r.t_req, abs=1e-12)


def test_link_asymmetry_is_the_remaining_error():
    r = camera_request(2.0, 0.05, 0.25, protocol="latest")
    err = age_at_reception(r.T_ss, r.T_age, r.T_hold) - r.age
    assert err == pytest.approx((r.d_up - r.d_down) / 2, abs=1e-12)


def test_gps_request_and_bad_delays():
    r = gps_request(1.1, 0.002, 0.003, rate=4.0)
    assert r.t_cap == pytest.approx(1.0) and r.T_ss == pytest.approx(0.005)
    assert age_at_reception(r.T_ss, r.T_age, r.T_hold) == pytest.approx(r.age, abs=1e-3)
    for bad in (-0.01, math.nan, math.inf):
        with pytest.raises(ValueError):
            camera_request(1.0, bad, 0.1)
    with pytest.raises(ValueError):
        camera_request(1.0, 0.1, 0.1, protocol="sometimes")


def test_pose_history_interpolates_and_refuses_outside():
    h = PoseHistory(5)
    for k in range(8):                                   # keeps t = 0.15 .. 0.35
        h.push(0.05 * k, [k * 0.01, -k * 0.02, math.pi - 0.05 + 0.04 * k])
    assert h.span() == pytest.approx((0.15, 0.35))
    p = h.at(0.275)                                      # between k = 5 and 6
    np.testing.assert_allclose(p[:2], [0.055, -0.11], atol=1e-12)
    # theta crosses +pi between k = 1 and 2 (not in the span here), wrap check between 5 and 6
    expect = (math.pi - 0.05 + 0.04 * 5.5 + math.pi) % (2 * math.pi) - math.pi
    assert (p[2] + math.pi) % (2 * math.pi) - math.pi == pytest.approx(expect, abs=1e-12)
    np.testing.assert_allclose(h.at(0.35), [0.07, -0.14, math.pi - 0.05 + 0.28])
    assert h.at(0.1) is None and h.at(0.4) is None and h.at(math.nan) is None
    h2 = PoseHistory(4)
    h2.push(0.0, [0.0, 0.0, 3.1])
    h2.push(1.0, [1.0, 0.0, -3.1])                       # +0.083 rad across the +-pi seam
    assert h2.at(0.5)[2] == pytest.approx(math.pi, abs=1e-9) or h2.at(0.5)[2] == pytest.approx(-math.pi, abs=1e-9)
