"""Rotation maths shared by the fit, the benches and QA: axis-angle vectors (N x 3) compared as rotations."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def geodesic_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row, the angle of the rotation taking a to b (degrees): the error measure for rotations."""
    a, b = (np.asarray(x, dtype=np.float64).reshape(-1, 3) for x in (a, b))
    return np.rad2deg((Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude())
