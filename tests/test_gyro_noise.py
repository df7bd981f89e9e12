"""The gyro's white noise from the gyro-encoder pair (estimation/adaptive.py::GyroWhiteNoise): known answers on
synthetic channels sampled as the NXT's sensors are (the encoders' step mean, the gyro's instantaneous sample)."""
import math

import numpy as np
import pytest

from evloc_drake.estimation.adaptive import GyroWhiteNoise
from evloc_drake.models.odometry_error import DifferentialOdometryError
from evloc_drake.models.sensors import (BOUNDARY_WEIGHTS, encoder_counts, encoders_to_body, step_means_at_boundary,
                                        step_means_rounding_variance)

TS, R, B = 0.05, 0.028, 0.15


def _channels(sigma_g, n_steps=6000, slip=0.0, track_error=0.0, seed=0, sub=20, v=0.14, turn=1.0):
    """(w_enc, w_gyr, motion) per step of a differential robot at ``v`` whose yaw rate follows a motor-like
    first-order response (tau 0.12 s) to a square-like command (legs at 0, turns at +-``turn``); each wheel's
    ground travel slips by N(0, slip |ds|) per step (the gyro sees the slip's turn, the encoders do not)."""
    rng = np.random.default_rng(seed)
    h, tau = TS / sub, 0.12
    w, cmd, t_switch = 0.0, 0.0, 0.0
    jL = jR = 0.0
    aL = aR = 0.0                                # rolled wheel angles (encoder shafts)
    c0 = (encoder_counts(aL), encoder_counts(aR))
    b_assumed = B * (1.0 + track_error)
    out = []
    for k in range(n_steps):
        nL, nR = rng.normal(0.0, 0.005, 2)       # the wheels' PWM ripple, through the motor's lag below
        for _ in range(sub):
            if k * TS >= t_switch:              # legs of 3-10 s, turns of 0.5-2 s
                cmd = rng.choice((-turn, turn)) if cmd == 0.0 else 0.0
                t_switch = k * TS + (rng.uniform(0.5, 2.0) if cmd else rng.uniform(3.0, 10.0))
            f = 1.0 - math.exp(-h / tau)
            w += (cmd - w) * f
            jL += (nL - jL) * f
            jR += (nR - jR) * f
            aL += (v + jL - 0.5 * B * w) * h / R
            aR += (v + jR + 0.5 * B * w) * h / R
        w_true = w + (jR - jL) / B
        dsL, dsR = (v + jL - 0.5 * B * w) * TS, (v + jR + 0.5 * B * w) * TS
        sL = rng.normal(0.0, math.sqrt(slip * abs(dsL))) if slip else 0.0
        sR = rng.normal(0.0, math.sqrt(slip * abs(dsR))) if slip else 0.0
        c1 = (encoder_counts(aL), encoder_counts(aR))
        _, _, _, w_enc = encoders_to_body(c1[0] - c0[0], c1[1] - c0[1], R, b_assumed, TS)
        c0 = c1
        w_gyr = w_true + (sR - sL) / (B * TS) + 0.005 + sigma_g * rng.standard_normal()
        out.append((w_enc, w_gyr, (dsL, dsR)))
    return out


def _estimate(chan, k_wheel=0.0, prior=0.02, skip_rounding=False):
    em = DifferentialOdometryError(track=B, k_wheel=k_wheel, Ts=TS)
    wv = 0.0 if skip_rounding else step_means_rounding_variance(GyroWhiteNoise.rounding_weights(), R, TS)
    est = GyroWhiteNoise(prior, window=10 ** 6)           # the whole run (a constant property of the gyro)
    for w_enc, w_gyr, motion in chan:
        est.update(w_enc, w_gyr, em.encoder_yaw_rate_variance(motion, wv))
    return est


@pytest.mark.parametrize("sigma_g, v, turn, lo, hi", [(0.06, 0.14, 1.0, 0.055, 0.066), (0.02, 0.14, 1.0, 0.018, 0.03),
                                                     (0.06, 0.28, 2.0, 0.057, 0.065)])
def test_white_noise_recovered_through_the_sampling_gap(sigma_g, v, turn, lo, hi):
    """The x3 gyro (0.06) within 10 %; at 0.02 the stencil's residual at the motor's ripple (w'' jumps every
    step) adds up to 0.02 rad/s in quadrature: the estimate errs high (a larger white heading noise). With
    fast turns (0.28 m/s, 2 rad/s) the gyro sample against the same step's encoder mean (no stencil) gives
    0.067."""
    chan = _channels(sigma_g, v=v, turn=turn)
    est = _estimate(chan, prior=0.005)
    assert lo <= math.sqrt(est.raw) <= hi
    # the pair without the stencil (gyro sample against the same step's encoder mean, rounding removed)
    # also holds the sampling gap
    d = np.array([g - e for e, g, _ in chan])
    naive = math.sqrt(np.var(d) - 2.0 * step_means_rounding_variance((1.0,), R, TS) / B ** 2)
    assert naive ** 2 - sigma_g ** 2 > 4e-4        # the gap: as large as the whole 0.02 gyro


def test_slip_and_calibration_error_are_not_taken_for_gyro_noise():
    """Wheel slip as the filter's prior (1e-5 m) is 2.6e-3 (rad/s)^2 in the pair at 0.14 m/s, six times the
    0.02 gyro's variance; a 3 % track error scales the encoders' rate in every turn (the lag-one difference
    cancels it)."""
    chan = _channels(0.06, slip=1e-5, track_error=0.03, seed=3)
    est = _estimate(chan, k_wheel=1e-5, prior=0.005)
    assert math.sqrt(est.raw) == pytest.approx(0.06, rel=0.1)
    # without subtracting the predicted slip the estimate is far above the truth
    assert math.sqrt(_estimate(chan, k_wheel=0.0, prior=0.005).raw) > 0.075


def test_rounding_prediction_matches_the_counter():
    """step_means_rounding_variance against the counter: a wheel whose speed varies by a few counts per step."""
    rng = np.random.default_rng(1)
    q = 2 * math.pi * R / 360
    a, c0, means, true = 0.0, 0, [], []
    for _ in range(40000):
        v = 0.1 + 0.01 * rng.standard_normal()
        a += v * TS / R
        c1 = encoder_counts(a)
        means.append((c1 - c0) * q / TS)
        true.append(v)
        c0 = c1
    err = np.array(means) - np.array(true)
    one = step_means_rounding_variance((1.0,), R, TS)
    assert one == pytest.approx((q / TS) ** 2 / 6)
    assert np.var(err) == pytest.approx(one, rel=0.05)
    wd = GyroWhiteNoise.rounding_weights()
    x = np.convolve(err, np.asarray(wd)[::-1], mode="valid")
    assert np.var(x) == pytest.approx(step_means_rounding_variance(wd, R, TS), rel=0.05)
    assert sum(BOUNDARY_WEIGHTS) == pytest.approx(1.0)
    # exact for a cubic rate: the step means of w = t^3 on cells [k-1, k]
    m = [((k + 1) ** 4 - k ** 4) / 4.0 for k in (-2, -1, 0, 1)]
    assert step_means_at_boundary(*m) == pytest.approx(0.0, abs=1e-12)


def test_clipped_at_the_prior_state_round_trip_and_bad_samples():
    chan = _channels(0.005, n_steps=1500)
    est = _estimate(chan, prior=0.04)
    assert est.sigma == pytest.approx(0.04) and est.raw < 0.04 ** 2      # never below the configured noise
    est2 = GyroWhiteNoise(0.02)
    for w_enc, w_gyr, _ in chan[:300]:
        est2.update(w_enc, w_gyr, 1e-4)
    copy = GyroWhiteNoise(0.02)
    copy.set_state(est2.get_state())
    assert len(est2.get_state()) == est2.state_size
    for w_enc, w_gyr, _ in chan[300:400]:
        assert copy.update(w_enc, w_gyr, 1e-4) == est2.update(w_enc, w_gyr, 1e-4)
    n = est2.count
    est2.update(float("nan"), 0.1, 1e-4)
    est2.update(0.1, 0.1, -1.0)
    assert est2.skipped == 2 and est2.count == n
    with pytest.raises(ValueError):
        GyroWhiteNoise(0.0)
