"""Known landmarks of an MRCLAM data set: positions (``Landmark_Groundtruth.dat``) and the barcode map.

Leung et al. (IJRR 2011): subjects 1-5 are the robots, 6-20 are cylindrical landmarks whose positions
were surveyed with the Vicon system (x, y and their standard deviations, ~1e-4 m).  ``Barcodes.dat`` maps
subject -> barcode; the camera logs (``RobotN_Measurement.dat``) report barcodes.
:func:`evloc_drake.data.mrclam.load_mrclam` already turns barcodes into subjects; this module turns
subject rows into landmark observations.

Bad input: a missing or malformed landmark file is a clear error (``FileNotFoundError`` /
``ValueError`` naming the file and line), so no landmark is lost silently; an observation of a subject
that is neither a robot nor in the landmark file is refused and counted (``unknown_landmark``), and
:meth:`LandmarkMap.position` raises :class:`UnknownLandmark` for it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Tuple

import numpy as np

LANDMARK_FILE = "Landmark_Groundtruth.dat"
BARCODE_FILE = "Barcodes.dat"


class UnknownLandmark(KeyError):
    """A subject that is not in the landmark file."""

    def __str__(self):
        return str(self.args[0]) if self.args else "unknown landmark"


@dataclass(frozen=True)
class LandmarkMap:
    positions: Dict[int, np.ndarray]     # subject -> (x, y) [m]
    sd: Dict[int, np.ndarray]            # subject -> (sd_x, sd_y) [m]
    source: Path

    def __contains__(self, subject) -> bool:
        return int(subject) in self.positions

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def subjects(self) -> Tuple[int, ...]:
        return tuple(sorted(self.positions))

    def position(self, subject) -> np.ndarray:
        try:
            return self.positions[int(subject)]
        except KeyError:
            raise UnknownLandmark(f"landmark {subject} is not in {self.source} "
                                  f"(it has {', '.join(map(str, self.subjects))})") from None

    def covariance(self, subject) -> np.ndarray:
        """2x2 covariance of the surveyed position (diagonal: the file gives sd_x and sd_y)."""
        self.position(subject)
        return np.diag(self.sd[int(subject)] ** 2)


def _rows(path: Path, ncols: int):
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (an MRCLAM_DatasetN folder holds {LANDMARK_FILE} and "
                                f"{BARCODE_FILE})")
    with open(path) as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                vals = None
            if vals is None or len(vals) != ncols or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{n}: expected {ncols} numbers, got {s!r}")
            yield n, vals


def load_landmarks(folder) -> LandmarkMap:
    """Read ``Landmark_Groundtruth.dat`` of an ``MRCLAM_DatasetN`` folder (subject, x, y, sd_x, sd_y)."""
    folder = Path(folder)
    path = folder / LANDMARK_FILE
    pos, sd = {}, {}
    for n, (s, x, y, sx, sy) in _rows(path, 5):
        if s != int(s) or s < 1:
            raise ValueError(f"{path}:{n}: subject {s:g} is not a positive integer")
        s = int(s)
        if s in pos:
            raise ValueError(f"{path}:{n}: landmark {s} listed twice")
        if sx < 0 or sy < 0:
            raise ValueError(f"{path}:{n}: negative standard deviation for landmark {s}")
        pos[s] = np.array([x, y])
        sd[s] = np.array([sx, sy])
    if not pos:
        raise ValueError(f"{path}: no landmark rows")
    return LandmarkMap(pos, sd, path)


def load_barcodes(folder) -> Dict[int, int]:
    """``Barcodes.dat``: subject -> barcode (both integers; duplicates are an error)."""
    path = Path(folder) / BARCODE_FILE
    out: Dict[int, int] = {}
    for n, (s, b) in _rows(path, 2):
        if s != int(s) or b != int(b):
            raise ValueError(f"{path}:{n}: subject and barcode must be integers")
        if int(s) in out or int(b) in out.values():
            raise ValueError(f"{path}:{n}: subject {int(s)} or barcode {int(b)} listed twice")
        out[int(s)] = int(b)
    return out


def landmark_observations(measurements, lmap: LandmarkMap, robots: Iterable[int]):
    """Split a robot's camera rows ``(t, subject, range, bearing)`` (subjects, as ``load_mrclam`` gives
    them): returns ``(rows (k, 4) of landmark observations, counts)``.  Rows of robots are skipped (they
    are robot-to-robot detections); a subject that is neither a robot nor a landmark is refused and
    counted in ``counts["unknown_landmark"]``; a non-positive or non-finite range or bearing in
    ``counts["bad_measurement"]``."""
    m = np.asarray(measurements, dtype=float).reshape(-1, 4)
    robots = set(int(r) for r in robots)
    counts = {"unknown_landmark": 0, "bad_measurement": 0}
    keep = np.zeros(len(m), dtype=bool)
    for k, (t, s, rho, phi) in enumerate(m):
        s = int(s)
        if s in robots:
            continue
        if s not in lmap:
            counts["unknown_landmark"] += 1
            continue
        if not (math.isfinite(rho) and math.isfinite(phi) and math.isfinite(t) and rho > 0):
            counts["bad_measurement"] += 1
            continue
        keep[k] = True
    return m[keep], counts
