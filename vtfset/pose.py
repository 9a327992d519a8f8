"""Rotation maths shared by the fit, the benches, the agree stage and QA: axis-angle vectors (N x 3)
compared as rotations, as Euler angles, and the jaw's opening angle."""

from __future__ import annotations

import numpy as np

from .heads.layout import JAW_ROTATION


def geodesic_degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row, the angle of the rotation taking a to b (degrees): the error measure for rotations."""
    from scipy.spatial.transform import Rotation  # half a second to import: loaded by the first use

    a, b = (np.asarray(x, dtype=np.float64).reshape(-1, 3) for x in (a, b))
    return np.rad2deg((Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude())


def euler_degrees(rotvecs: np.ndarray) -> np.ndarray:
    """N x 3 axis-angle to (pitch, yaw, roll) in degrees: rotations about x, y, z in the synthetic
    corpus's convention (scipy's extrinsic "xyz")."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(rotvecs, dtype=np.float64)).as_euler("xyz", degrees=True)


def jaw_degrees(pose: np.ndarray) -> np.ndarray:
    """Jaw opening: the angle of the jaw rotation, degrees."""
    return np.degrees(np.linalg.norm(np.asarray(pose, dtype=np.float64)[:, JAW_ROTATION], axis=1))
