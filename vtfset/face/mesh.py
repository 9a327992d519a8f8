"""MediaPipe Face Mesh: 468 face landmarks with relative depth, from one face crop.

The model is MediaPipe's `face_landmark.tflite` (Apache-2.0, Google), the file that ships in the
mediapipe 0.10.14 wheel under `mediapipe/modules/face_landmark/`. Installing mediapipe itself would
pull opencv-python over our opencv-contrib-python-headless, so the set-up (`make setup`, i.e.
`python -m vtfset.face.mesh --install`) downloads that wheel without dependencies, checks and
extracts the one file into the virtual environment (`<venv>/share/vtfset/face_landmark.tflite`)
and nothing else. It runs on the LiteRT interpreter (`ai-edge-litert`, the TFLite runtime).

The model's contract (MediaPipe's face_landmark graph): a 192 x 192 RGB region of interest, values
in [0, 1], a square around the face about 1.5 x its size, rotated so the eyes are level; it returns
468 x (x, y, z) in ROI pixels, z on the same scale as x with the face's centre near 0 (smaller is
nearer the camera), and a face-presence logit. Over a video MediaPipe takes each frame's ROI from
the previous frame's landmarks (`track`), which is what follows fast motion: the detector's boxes
are only every few frames.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from vtfset.lazy import lazy_module

cv2 = lazy_module("cv2")

WHEEL = "mediapipe==0.10.14"
MEMBER = "mediapipe/modules/face_landmark/face_landmark.tflite"
SHA256 = "1055cb9d4a9ca8b8c688902a3a5194311138ba256bcc94e336d8373a5f30c814"
MODEL_ENV = "VTFSET_FACE_MESH_MODEL"  # a model file elsewhere (e.g. an offline machine's copy)
INPUT = 192
N_POINTS = 468
ROI_SCALE = 1.5  # MediaPipe's landmarks-to-ROI scale (face_landmark_landmarks_to_roi)

# Mesh indices (MediaPipe's canonical face mesh topology).
EYE_OUTER = (33, 263)  # the subject's right / left eye outer corners: the ROI's rotation, face size
LIP_INNER = (13, 14)  # upper / lower inner lip on the midline: mouth opening
FOREHEAD, NOSE_BASE = 10, 2  # the face's up axis, both rigid (the chin moves with the jaw)
CHEEKS = (234, 454)  # the face's outline at the cheekbones: a second, wider left-right axis


class MeshUnavailable(RuntimeError):
    pass


def model_path() -> Path:
    override = os.environ.get(MODEL_ENV)
    return Path(override) if override else Path(sys.prefix) / "share" / "vtfset" / "face_landmark.tflite"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def install_model(dest: Path | None = None) -> Path:
    """Download the mediapipe wheel without its dependencies, extract the Face Mesh model, check its
    checksum. Does nothing if a good copy is already there (the set-up runs it every time)."""
    dest = dest or model_path()
    if dest.is_file() and _sha256(dest) == SHA256:
        return dest
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
                        WHEEL, "-d", tmp], check=True)
        wheels = sorted(Path(tmp).glob("mediapipe-*.whl"))
        if not wheels:
            raise MeshUnavailable(f"pip download {WHEEL} gave no wheel in {tmp}")
        with zipfile.ZipFile(wheels[0]) as z, z.open(MEMBER) as src:
            dest.parent.mkdir(parents=True, exist_ok=True)
            partial = dest.with_suffix(".partial")
            with open(partial, "wb") as f:
                shutil.copyfileobj(src, f)
    if _sha256(partial) != SHA256:
        partial.unlink()
        raise MeshUnavailable(f"{MEMBER} in {wheels[0].name} has an unexpected checksum (expected {SHA256})")
    partial.replace(dest)
    return dest


@dataclass(frozen=True)
class Roi:
    """A square region of an image: centre, side in pixels, rotation in radians (counter-clockwise
    as seen on screen, i.e. the image's content is turned back by it)."""
    cx: float
    cy: float
    side: float
    angle: float = 0.0

    def to_input(self) -> np.ndarray:
        """2 x 3 affine from image pixels to the model's 192 input pixels (OpenCV's convention)."""
        s = INPUT / self.side
        c, n = np.cos(self.angle), np.sin(self.angle)
        # Rotate by the ROI's angle about its centre, then scale into the input's centre.
        rot = np.array([[c, n], [-n, c]]) * s
        centre = np.array([self.cx, self.cy])
        t = np.array([(INPUT - 1) / 2, (INPUT - 1) / 2]) - rot @ centre
        return np.hstack([rot, t[:, None]])


def roi_from_landmarks(points: np.ndarray, scale: float = ROI_SCALE) -> Roi:
    """MediaPipe's next-frame ROI from a frame's landmarks: level the eyes, the square around the
    rotated points' bounding box, scaled."""
    a, b = points[EYE_OUTER[0], :2], points[EYE_OUTER[1], :2]
    angle = float(np.arctan2(-(b[1] - a[1]), b[0] - a[0]))
    c, n = np.cos(angle), np.sin(angle)
    xy = points[:, :2]
    centre0 = (xy.min(0) + xy.max(0)) / 2
    rot = np.array([[c, -n], [n, c]])  # into the levelled frame
    local = (xy - centre0) @ rot
    lo, hi = local.min(0), local.max(0)
    mid = centre0 + rot @ ((lo + hi) / 2)
    return Roi(float(mid[0]), float(mid[1]), float((hi - lo).max() * scale), angle)


def roi_from_five(marks: np.ndarray, centre: tuple[float, float], side: float) -> Roi:
    """A first ROI from the detector's 5 points (eyes level) around a given centre and side."""
    (lx, ly), (rx, ry) = marks[0], marks[1]
    return Roi(centre[0], centre[1], side, float(np.arctan2(-(ry - ly), rx - lx)))


@contextlib.contextmanager
def _native_stderr_silenced() -> Iterator[None]:
    """File descriptor 2 pointed at /dev/null for a moment: native code's own log lines cannot be
    turned off from Python. Python-level errors still raise as usual."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


class FaceMesh:
    """One LiteRT interpreter; `landmarks` runs one ROI of one frame."""

    def __init__(self, threads: int = 1, path: Path | None = None):
        path = path or model_path()
        if not path.is_file():
            raise MeshUnavailable(f"the Face Mesh model {path} is missing: run `make setup` "
                                  f"(or `python -m vtfset.face.mesh --install`), or point {MODEL_ENV} at a copy "
                                  f"of {MEMBER} from the {WHEEL} wheel")
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError as e:
            raise MeshUnavailable(f"the LiteRT runtime is missing ({e}): pip install ai-edge-litert "
                                  "(`make setup` does)") from None
        with _native_stderr_silenced():  # LiteRT's C++ prints an INFO line per interpreter it makes
            self.interpreter = Interpreter(model_path=str(path), num_threads=max(1, threads))
            self.interpreter.allocate_tensors()
        (inp,) = self.interpreter.get_input_details()
        if tuple(inp["shape"]) != (1, INPUT, INPUT, 3):
            raise MeshUnavailable(f"{path}: input shape {tuple(inp['shape'])}, expected (1, {INPUT}, {INPUT}, 3)")
        self._input = inp["index"]
        outs = {int(np.prod(d["shape"])): d["index"] for d in self.interpreter.get_output_details()}
        if N_POINTS * 3 not in outs or 1 not in outs:
            raise MeshUnavailable(f"{path}: outputs of sizes {sorted(outs)}, expected {N_POINTS * 3} and 1")
        self._points, self._presence = outs[N_POINTS * 3], outs[1]

    def landmarks(self, rgb: np.ndarray, roi: Roi) -> tuple[np.ndarray, float]:
        """468 x 3 landmarks in the image's pixels (z scaled like x) and the face presence (0..1)."""
        m = roi.to_input()
        patch = cv2.warpAffine(rgb, m, (INPUT, INPUT), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        self.interpreter.set_tensor(self._input, (patch.astype(np.float32) / 255.0)[None])
        self.interpreter.invoke()
        raw = self.interpreter.get_tensor(self._points).reshape(N_POINTS, 3).astype(np.float64)
        logit = float(self.interpreter.get_tensor(self._presence).reshape(()))
        inv = cv2.invertAffineTransform(m)
        out = np.empty_like(raw)
        out[:, :2] = raw[:, :2] @ inv[:, :2].T + inv[:, 2]
        out[:, 2] = raw[:, 2] * roi.side / INPUT
        return out, float(1 / (1 + np.exp(-logit)))


def mouth_opening(points: np.ndarray) -> np.ndarray:
    """N x 468 x 3 -> N: the inner lips' distance over the outer eye corners' distance (both in 3D,
    so turning the head shortens neither much)."""
    lips = np.linalg.norm(points[:, LIP_INNER[0]] - points[:, LIP_INNER[1]], axis=-1)
    eyes = np.linalg.norm(points[:, EYE_OUTER[0]] - points[:, EYE_OUTER[1]], axis=-1)
    return lips / np.maximum(eyes, 1e-6)


MOUTH_BOX = (61, 291, 0, 17)  # mouth corners (x), upper lip's top and lower lip's bottom (y)
FACE_BOX = (234, 454, 10, 152)  # cheeks (x), forehead's top and chin (y)


def mouth_detail(grey: np.ndarray, points: np.ndarray) -> float | None:
    """One frame's mean gradient strength (Sobel) in the mouth's box over that in the face's box.

    Lips, their corners and the teeth are the lower face's strongest edges, so the mouth reads
    above the face's average; a hand, a microphone or a blur over the mouth reads below it. None
    when either box is empty (the mesh off the picture)."""
    grey = grey.astype(np.float32)
    strength = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))

    def box(left: int, right: int, top: int, bottom: int, margin_x: float, margin_y: float) -> np.ndarray:
        x0, x1, y0, y1 = points[left, 0], points[right, 0], points[top, 1], points[bottom, 1]
        mx, my = margin_x * (x1 - x0), margin_y * (y1 - y0)
        h, w = strength.shape
        return strength[int(np.clip(y0 - my, 0, h)):int(np.clip(y1 + my, 0, h)),
                        int(np.clip(x0 - mx, 0, w)):int(np.clip(x1 + mx, 0, w))]

    mouth, face = box(*MOUTH_BOX, 0.1, 0.15), box(*FACE_BOX, 0.0, 0.0)
    if not mouth.size or not face.size or face.mean() <= 0:
        return None
    return float(mouth.mean() / face.mean())


# The inner lips' contour, in order around the mouth (MediaPipe's FACEMESH_LIPS inner ring).
INNER_LIP_RING = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 324, 318, 402, 317, 14, 87, 178, 88, 95)
LIP_SHAPE = ("inner_height", "outer_height", "outer_width", "inner_width", "jaw_drop", "upper_lip_raise",
             "chin_to_lower_lip", "corner_height", "inner_area")


def lip_shape(points: np.ndarray) -> np.ndarray:
    """N x 468 x 3 -> N x len(LIP_SHAPE): the lips' shape in the face's own frame (eye line level,
    outer eye corners one unit apart), so a head that turns in the image or comes closer changes
    none of them. Heights are down the face, widths across; the corner height is how far the lip
    corners sit below the lips' centre (a smile raises them); the area is the inner lips' polygon's."""
    p = np.asarray(points, dtype=np.float64)[..., :2]
    left, right = p[:, EYE_OUTER[0]], p[:, EYE_OUTER[1]]
    axis = right - left
    eyes = np.maximum(np.linalg.norm(axis, axis=-1), 1e-6)
    cos, sin = (axis[:, 0] / eyes)[:, None], (axis[:, 1] / eyes)[:, None]
    q = p - ((left + right) / 2)[:, None]
    x = (q[..., 0] * cos + q[..., 1] * sin) / eyes[:, None]
    y = (-q[..., 0] * sin + q[..., 1] * cos) / eyes[:, None]

    def across(a: int, b: int) -> np.ndarray:
        return np.hypot(x[:, a] - x[:, b], y[:, a] - y[:, b])

    ring = list(INNER_LIP_RING)
    rx, ry = x[:, ring], y[:, ring]
    area = 0.5 * np.abs((rx * np.roll(ry, -1, 1) - np.roll(rx, -1, 1) * ry).sum(1))
    return np.stack([
        y[:, 14] - y[:, 13],  # inner lips apart
        y[:, 17] - y[:, 0],  # outer lips apart
        across(61, 291),  # lip corners
        across(78, 308),  # inner corners
        y[:, 152] - y[:, 1],  # chin below the nose tip
        y[:, 0] - y[:, NOSE_BASE],  # upper lip below the nose base
        y[:, 152] - y[:, 17],  # chin below the lower lip
        (y[:, 61] + y[:, 291]) / 2 - (y[:, 13] + y[:, 14]) / 2,
        area,
    ], axis=1)


def head_angles(points: np.ndarray) -> np.ndarray:
    """N x 468 x 3 -> N x 3 (pitch, yaw, roll) in degrees, a geometric proxy for head pose.

    The face's left-right axis (outer eye corners plus cheekbones) and up axis (nose base to
    forehead) in the mesh's 3D (x right, y down, z away from the camera) give a rotation; pitch is
    the up axis's tilt towards the camera, yaw the left-right axis's, roll its in-image angle. Only
    rigid points are used, so the jaw does not move it. Signs follow the synthetic corpus's
    convention (scipy's extrinsic xyz of the FLAME head's global rotation, as vtfset.qa.metrics
    reads it), checked against its ground truth (docs/media.md)."""
    p = np.asarray(points, dtype=np.float64)
    right = (p[:, EYE_OUTER[1]] - p[:, EYE_OUTER[0]]) + (p[:, CHEEKS[1]] - p[:, CHEEKS[0]])
    up = p[:, FOREHEAD] - p[:, NOSE_BASE]
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    up -= (up * right).sum(-1, keepdims=True) * right  # Gram-Schmidt: up orthogonal to right
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    yaw = np.degrees(np.arcsin(np.clip(right[:, 2], -1, 1)))
    # y is down and z away from the camera in the mesh; the truth's pitch and roll turn the other way.
    pitch = np.degrees(np.arcsin(np.clip(-up[:, 2], -1, 1)))
    roll = -np.degrees(np.arctan2(right[:, 1], right[:, 0]))
    return np.stack([pitch, yaw, roll], axis=1)


if __name__ == "__main__":
    if sys.argv[1:] != ["--install"]:
        sys.exit("usage: python -m vtfset.face.mesh --install")
    print(f"Face Mesh model: {install_model()}")
