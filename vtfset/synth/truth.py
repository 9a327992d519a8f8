"""The synthetic corpus's per-video ground truth, `truth/<video_id>.npz` (format in docs/synth.md).

The camera is DECA's (s, tx, ty) relative to a square box in source pixels, `box` = (x0, y0, side):
a model point X lands on source pixel

    u = x0 + (s (X_x + tx) + 1) side / 2,   v = y0 + (-s (X_y + ty) + 1) side / 2

`rebox_camera` re-expresses a camera relative to another box (e.g. the crop stage's), which is
how a recovered camera is compared with the truth.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from vtfset.heads.view import View, frame_view
from vtfset.synth.scene import box_to_frame

TRUTH_VERSION = 1
PER_FRAME_KEYS = ("time", "shape", "tex", "exp", "pose", "cam", "box", "light", "detail", "landmarks5", "loudness")


def write_truth(path: str | os.PathLike[str], arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Save the per-frame arrays (PER_FRAME_KEYS) and the video's metadata as JSON under `meta`."""
    missing = [key for key in PER_FRAME_KEYS if key not in arrays]
    if missing:
        raise ValueError(f"truth for {path} lacks {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(temporary, meta=np.array(json.dumps({"truth_version": TRUTH_VERSION, **meta})), **arrays)
    os.replace(temporary, path)
    return path


def load_truth(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict]:
    """The per-frame arrays and the metadata of a truth file."""
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files if key != "meta"}
        meta = json.loads(str(data["meta"]))
    return arrays, meta


def truth_view(cam: np.ndarray, box: np.ndarray, frame_size: tuple[int, int]) -> View:
    """The source-frame view of one frame's camera and box (for rendering or projecting)."""
    return frame_view(cam, box_to_frame(box, 1.0), 1.0, frame_size)


def rebox_camera(cam: np.ndarray, box: np.ndarray, new_box: np.ndarray) -> np.ndarray:
    """The cameras (N x 3) that put every point where `cam` in `box` does, relative to `new_box` (N x 3)."""
    cam, box, new_box = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (cam, box, new_box))
    s, tx, ty = cam.T
    x0, y0, side = box.T
    nx0, ny0, nside = new_box.T
    new_s = s * side / nside
    new_tx = tx + (2 * (x0 - nx0) + side - nside) / (s * side)
    new_ty = ty - (2 * (y0 - ny0) + side - nside) / (s * side)
    return np.stack([new_s, new_tx, new_ty], 1)
