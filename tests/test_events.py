"""events.py (6.1), (6.6)/(6.7), GPS gating; delay.py (8.1)/(8.2) - hand-computed cases."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.delay import (compensate_delay, delay_interval, simplified_correction,
                                          simplified_delay_interval)
from evloc_drake.estimation.events import (area_ratio, ellipse_area_3sigma, ellipse_semi_axes,
                                           gps_gate, scale_R_by_nsat, trace_ratio)


def test_area_diag():
    assert ellipse_area_3sigma(np.diag([1.0, 4.0])) == pytest.approx(9 * math.pi * 2)
    a, b = ellipse_semi_axes(np.diag([1.0, 4.0]))
    assert (a, b) == (pytest.approx(3.0), pytest.approx(6.0))   # 3 sqrt(1), 3 sqrt(4)
    assert ellipse_area_3sigma(np.eye(2) * 0.01) == pytest.approx(9 * math.pi * 0.01)


@pytest.mark.parametrize("ang", [0.0, 0.3, math.pi / 4, 1.2, -2.0])
def test_area_rotated(ang):
    R = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    P = R @ np.diag([1e-4, 9e-4]) @ R.T
    a, b = ellipse_semi_axes(P)
    assert a == pytest.approx(3 * 1e-2) and b == pytest.approx(3 * 3e-2)
    assert ellipse_area_3sigma(P) == pytest.approx(9 * math.pi * math.sqrt(np.linalg.det(P)))
    assert ellipse_area_3sigma(P) == pytest.approx(9 * math.pi * 3e-4)


def test_area_hand_offdiag():
    P = np.array([[2.0, 1.0], [1.0, 2.0]])   # eigenvalues 1, 3 ; det 3
    assert ellipse_area_3sigma(P) == pytest.approx(9 * math.pi * math.sqrt(3.0))
    assert ellipse_area_3sigma(np.pad(P, (0, 1))) == pytest.approx(9 * math.pi * math.sqrt(3.0))


def test_area_degenerate_guard():
    assert ellipse_area_3sigma(np.array([[1.0, 1.0], [1.0, 1.0]])) == pytest.approx(0.0, abs=1e-12)
    assert ellipse_area_3sigma(np.zeros((2, 2))) == 0.0
    assert ellipse_area_3sigma(np.diag([1.0, 0.0])) == 0.0
    assert ellipse_area_3sigma(np.array([[1.0, 2.0], [2.0, 1.0]])) == 0.0   # non-PSD


def test_area_ratio_and_trace():
    A = 0.148 * 0.220
    P = np.diag([1e-4, 1e-4])
    assert area_ratio(P, A) == pytest.approx(9 * math.pi * 1e-4 / A)
    assert trace_ratio(np.diag([1.0, 2.0, 0.5])) == pytest.approx(3.5)


def test_gps_gate_strict_and_scaling():
    assert not gps_gate(6, 6)
    assert gps_gate(7, 6)
    assert not gps_gate(float("nan"), 6)
    R = np.diag([1.0, 1.0, 0.1])
    np.testing.assert_allclose(scale_R_by_nsat(R, 8, 8), R)
    np.testing.assert_allclose(scale_R_by_nsat(R, 4, 8), 2 * R)
    np.testing.assert_allclose(scale_R_by_nsat(R, 16, 8), 0.5 * R)
    assert np.all(np.isinf(scale_R_by_nsat(R, 0, 8)))


def test_delay_81_hand():
    # dT = 0.05 + 0.5 (0.25 - 0.05) = 0.15
    assert delay_interval(0.05, 0.25) == pytest.approx(0.15)
    z = compensate_delay([1.0, 2.0, 0.5], 0.05, 0.25, (0.2, -0.1))
    np.testing.assert_allclose(z, [1.0 + 0.03, 2.0 - 0.015, 0.5])


def test_simplified_82_sign_corrected():
    # dT = (0.25 - 0.05)/2 = 0.1 ; event estimate (1, 1), v = (0.1, 0), camera (1.05, 0.9)
    assert simplified_delay_interval(0.05, 0.25) == pytest.approx(0.1)
    pose_ev = [1.0, 1.0, 0.0]
    pose_kf = [1.05, 1.0, 0.02]          # robot moved on 0.05 m since the event
    z = [1.05, 0.9, 0.01]
    out = simplified_correction(pose_kf, pose_ev, z, 0.05, 0.25, (0.1, 0.0))
    # dX = (1 + 0.01) - 1.05 = -0.04 -> x = 1.05 + 0.04 = 1.09 ; dY = 1 - 0.9 = 0.1 -> y = 0.9
    np.testing.assert_allclose(out, [1.09, 0.9, 0.01])
    # with a perfect estimate and no motion the correction is the identity
    out = simplified_correction([1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 1.0, 0.0], 0.05, 0.05, (0, 0))
    np.testing.assert_allclose(out, [1.0, 1.0, 0.0])
    # it moves the estimate toward the measurement: est error 0.1 -> corrected to truth
    truth_now = 2.0
    out = simplified_correction([truth_now + 0.1, 0, 0], [truth_now + 0.1, 0, 0], [truth_now, 0, 0],
                                0.0, 0.0, (0, 0))
    assert out[0] == pytest.approx(truth_now)
