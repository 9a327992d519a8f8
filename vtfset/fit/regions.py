"""Face Mesh's points by region, and the fit's weight for each (MediaPipe's canonical mesh numbering:
the lip and face-oval contours of its FACEMESH_LIPS and FACEMESH_FACE_OVAL connection sets)."""

from __future__ import annotations

import numpy as np

from .config import FitConfig

LIPS = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 185, 40, 39, 37, 0, 267, 269, 270, 409,  # outer
        78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 191, 80, 81, 82, 13, 312, 311, 310, 415)  # inner
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377, 152, 148,
             176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
# The outline below the mouth corners' height: the chin and the jaw line, which the jaw moves.
JAW_LINE = (361, 288, 397, 365, 379, 378, 400, 377, 152, 148, 176, 149, 150, 136, 172, 58, 132)
INNER_LIPS = (13, 14)  # the midline's inner lips: the mouth opening


def point_weights(ids: np.ndarray, config: FitConfig) -> np.ndarray:
    """The data term's weight of each Face Mesh point in `ids`."""
    weights = np.full(len(ids), config.weight_interior)
    for i, point in enumerate(np.asarray(ids).tolist()):
        if point in LIPS:
            weights[i] = config.weight_lips
        elif point in JAW_LINE:
            weights[i] = config.weight_jaw_line
        elif point in FACE_OVAL:
            weights[i] = config.weight_contour
    return weights
