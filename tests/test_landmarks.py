"""MRCLAM landmarks: loader with clear errors, observation split with counts, range/bearing model."""

import math

import numpy as np
import pytest

from evloc_drake.data import landmarks as lm
from evloc_drake.data import mrclam as mc
from evloc_drake.models import landmark as lmm

HEAD = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# Subject # x y sdx sdy\n"


def _write(tmp_path, rows):
    (tmp_path / lm.LANDMARK_FILE).write_text(HEAD + "".join(rows))
    return tmp_path


def test_loader_reads_positions_and_sd(tmp_path):
    L = lm.load_landmarks(_write(tmp_path, ["6 0.5 -4.0 0.0001 0.0002\n", "7 1.0 2.0 0.0003 0.0004\n"]))
    assert L.subjects == (6, 7) and len(L) == 2 and 7 in L and 8 not in L
    assert L.position(7) == pytest.approx([1.0, 2.0])
    assert L.covariance(6) == pytest.approx(np.diag([1e-8, 4e-8]))


def test_loader_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="Landmark_Groundtruth.dat: not found"):
        lm.load_landmarks(tmp_path)
    with pytest.raises(ValueError, match=r"Landmark_Groundtruth.dat:4: expected 5 numbers"):
        lm.load_landmarks(_write(tmp_path, ["6 0.5 -4.0 0.0001 0.0002\n", "7 1.0 two 0.1 0.1\n"]))
    with pytest.raises(ValueError, match="landmark 6 listed twice"):
        lm.load_landmarks(_write(tmp_path, ["6 0.5 -4.0 0.0001 0.0002\n", "6 1.0 2.0 0.1 0.1\n"]))
    with pytest.raises(ValueError, match="not a positive integer"):
        lm.load_landmarks(_write(tmp_path, ["6.5 0.5 -4.0 0.0001 0.0002\n"]))
    with pytest.raises(ValueError, match="no landmark rows"):
        lm.load_landmarks(_write(tmp_path, []))


def test_unknown_landmark_error_and_refused_observations_counted(tmp_path):
    L = lm.load_landmarks(_write(tmp_path, ["6 0.5 -4.0 0.0001 0.0002\n"]))
    with pytest.raises(lm.UnknownLandmark, match=r"landmark 9 is not in .*\(it has 6\)"):
        L.position(9)
    meas = np.array([[0.0, 6, 2.0, 0.1],      # landmark
                     [0.1, 2, 1.0, 0.0],      # a robot: a robot detection, not counted
                     [0.2, 9, 1.5, 0.2],      # not a robot, not in the file: refused, counted
                     [0.3, 6, -1.0, 0.1],     # non-positive range: refused, counted
                     [0.4, 6, 3.0, np.nan]])
    obs, counts = lm.landmark_observations(meas, L, robots=(1, 2, 3, 4, 5))
    assert obs[:, 0] == pytest.approx([0.0])
    assert counts == {"unknown_landmark": 1, "bad_measurement": 2}


def test_range_bearing_model_and_jacobians_by_finite_differences():
    pose = np.array([0.3, -0.2, 2.9])
    l = np.array([-1.0, 1.5])
    h, H, G = lmm.landmark_range_bearing(pose, l)
    d = l - pose[:2]
    assert h[0] == pytest.approx(math.hypot(*d))
    assert h[1] == pytest.approx(float(np.angle(np.exp(1j * (math.atan2(d[1], d[0]) - pose[2])))))
    eps = 1e-6
    for k in range(3):
        e = np.zeros(3); e[k] = eps
        hp, hm = lmm.landmark_range_bearing(pose + e, l)[0], lmm.landmark_range_bearing(pose - e, l)[0]
        assert (hp - hm) / (2 * eps) == pytest.approx(H[:, k], abs=1e-6)
    for k in range(2):
        e = np.zeros(2); e[k] = eps
        hp, hm = lmm.landmark_range_bearing(pose, l + e)[0], lmm.landmark_range_bearing(pose, l - e)[0]
        assert (hp - hm) / (2 * eps) == pytest.approx(G[:, k], abs=1e-6)
    with pytest.raises(ValueError, match="on the landmark"):
        lmm.landmark_range_bearing(np.array([1.0, 1.0, 0.0]), np.array([1.0, 1.0]))


def test_landmark_rows_wrap_and_landmark_covariance():
    pose = np.array([0.0, 0.0, 0.0])
    l = np.array([-1.0, 1e-9])                  # bearing ~ +pi
    nu, H, R = lmm.landmark_rows(pose, l, 1.0, -math.pi + 0.01, 0.01, 0.001)
    assert nu[0] == pytest.approx(0.0, abs=1e-9)
    assert nu[1] == pytest.approx(0.01, abs=1e-6)           # across the cut: +0.01, not -2 pi + 0.01
    C = np.diag([0.04, 0.09])
    _, _, R2 = lmm.landmark_rows(pose, l, 1.0, 3.1, 0.01, 0.001, landmark_cov=C)
    _, _, G = lmm.landmark_range_bearing(pose, l)
    assert R2 - R == pytest.approx(G @ C @ G.T)


DATA = mc.find_data_dir()


@pytest.mark.skipif(DATA is None, reason="MRCLAM_Dataset6 not found")
def test_real_dataset6_landmarks():
    L = lm.load_landmarks(DATA)
    assert L.subjects == tuple(range(6, 21))
    assert L.position(6) == pytest.approx([0.58831396, -4.28264845])
    assert lm.load_barcodes(DATA)[6] == 63
    data = mc.load_mrclam(DATA)
    for r, log in data.robots.items():
        obs, counts = lm.landmark_observations(log.measurements, L, data.robots)
        assert len(obs) > 1000 and counts["unknown_landmark"] == 0
