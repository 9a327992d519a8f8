"""QA metrics of one clip: how well the fitted head sits on the detected face, and how steadily.

Coordinates. The crop stage's landmarks and the encoder's 224 <- 512 transform use OpenCV's pixel
convention (the centre of pixel i is at i); DECA's camera and the renderer use continuous pixels
(the image's top-left corner is 0). Everything here is in continuous pixels of the 512 crop: a
detected landmark moves by half a pixel, and the camera goes from the 224 crop through the
encoder's transform into the 512 crop, exactly as the renders do.

Metrics, all scale-free where they can be (divided by the face size, the detected face box's mean
side in crop pixels, so a 100 px face and a 400 px face are judged alike):
- landmark_error: the head model's five landmarks projected vs the detector's, mean distance.
- jitter: mean length of the second difference of the projected five points per frame (on-screen
  shake), raw and smoothed; pose and jaw jitter in degrees as well.
- face_size_px: the face box side in source pixels (median; the min as well).
- detection_score, interpolated_share (frames bridged across missed detections, not the frames
  between detector runs): from the tracker, when its arrays are given.
- identity_spread: median absolute deviation of the raw shape (and tex) coefficients over frames,
  the same figure as the smooth stage's record.
"""

from __future__ import annotations

import numpy as np

from vtfset.heads import HeadModel, crop_to_pixels, project_orthographic
from vtfset.heads.layout import GLOBAL_ROTATION
from vtfset.heads.view import View, frame_view
from vtfset.pose import euler_degrees, jaw_degrees

from .config import RENDER_FLAGS, FlagThresholds
from .inputs import ClipArrays

ENCODER_SIZE = 224  # DECA's input, the crop the camera was regressed in
VERTEX_CHUNK = 64  # frames posed at once: bounds memory to the chunk, not the clip
# Scores in [0, 1] are compared by their shortfall from a perfect 1, (1 - value) / (1 - threshold):
# the plain threshold / value would put every clip with a near-perfect score at 0.85 of suspicion.
SHORTFALL = ("detection_score",)
# The render stage's flags, each judged by the metric and the threshold of its name, and the
# per-frame threshold behind bad_frame_share.
THRESHOLD_NAMES = tuple(f.name for f in RENDER_FLAGS) + ("landmark_error_frame",)
MAX_RATIO = 1e6  # a ratio for "infinitely bad" that JSON can carry


def cv_to_continuous() -> np.ndarray:
    """3 x 3 shift from OpenCV pixel coordinates (centre of pixel i at i) to continuous ones."""
    return np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])


def crop_from_encoder(crop224_from_crop: np.ndarray) -> np.ndarray:
    """Continuous 512-crop pixels from continuous 224-crop pixels, via the encoder's transform."""
    shift = cv_to_continuous()
    return shift @ np.linalg.inv(crop224_from_crop) @ np.linalg.inv(shift)


def crop_view(cam: np.ndarray, crop224_from_crop: np.ndarray, crop_size: int) -> View:
    """The renderer's view of DECA's camera `cam`, regressed in the 224 crop, in the 512 crop."""
    return frame_view(cam, crop_from_encoder(crop224_from_crop), ENCODER_SIZE, (crop_size, crop_size))


def project(points: np.ndarray, cam: np.ndarray, crop224_from_crop: np.ndarray) -> np.ndarray:
    """N x P x 3 model points with N cameras to N x P x 2 continuous 512-crop pixels (as crop_view)."""
    pixels224 = crop_to_pixels(project_orthographic(points, cam.astype(np.float64))[..., :2], ENCODER_SIZE)
    m = crop_from_encoder(crop224_from_crop)
    return pixels224 @ m[:2, :2].T + m[:2, 2]


def model_landmarks(head: HeadModel, coefficients: dict[str, np.ndarray]) -> np.ndarray | None:
    """The head's five landmarks posed by the coefficients, N x 5 x 3 (None: the model has none)."""
    if head.landmarks5 is None:
        return None
    n = len(coefficients["pose"])
    out = np.empty((n, len(head.landmarks5), 3))
    for a in range(0, n, VERTEX_CHUNK):
        b = min(n, a + VERTEX_CHUNK)
        vertices = head.vertices(coefficients["shape"][a:b], coefficients["exp"][a:b], coefficients["pose"][a:b])
        out[a:b] = head.landmarks5.locate(vertices)
    return out


def face_size_crop(arrays: ClipArrays) -> np.ndarray:
    """Per-frame face size in crop pixels: the face box's mean side times the crop transform's scale."""
    side = ((arrays.box[:, 2] - arrays.box[:, 0]) + (arrays.box[:, 3] - arrays.box[:, 1])) / 2
    scale = np.sqrt(np.abs(np.linalg.det(arrays.transform[:, :2, :2])))
    return side * scale


def second_difference(points: np.ndarray) -> np.ndarray:
    """Per-frame mean length of the second difference of N x P x 2 points (0 at the two ends)."""
    out = np.zeros(len(points))
    if len(points) > 2:
        out[1:-1] = np.linalg.norm(points[2:] - 2 * points[1:-1] + points[:-2], axis=-1).mean(-1)
    return out


def bridged_frames(detected: np.ndarray) -> np.ndarray:
    """Frames the tracker filled across a missed detection.

    The detector runs on every stride-th frame and the frames between are always interpolated, so
    those say nothing about quality; a gap longer than the stride means the detector ran and found
    no face there. The stride is read off the track: the most common spacing between detections.
    """
    where = np.flatnonzero(detected)
    out = np.zeros(len(detected), dtype=bool)
    if len(where) < 2:
        out[:] = ~detected
        return out
    gaps = np.diff(where)
    values, counts = np.unique(gaps, return_counts=True)
    stride = values[np.argmax(counts)]
    for a, gap in zip(where[:-1], gaps):
        if gap > stride:
            out[a + 1:a + gap] = True
    out[:where[0]] = where[0] >= stride  # clip starts inside a gap longer than the stride
    out[where[-1] + 1:] = len(detected) - 1 - where[-1] >= stride
    return out


def _mean_abs_second_difference(x: np.ndarray) -> float:
    return float(np.abs(np.diff(x, 2, axis=0)).mean()) if len(x) > 2 else 0.0


def clip_metrics(arrays: ClipArrays, head: HeadModel, crop_size: int, thresholds: FlagThresholds) -> dict:
    """Per-clip metrics and the per-frame figures behind them.

    Returns {"clip": {...}, "frames": {...}}: "clip" holds JSON-able floats (None where a metric
    cannot be had), "frames" N-long arrays (landmark error, jitter, badness) for choosing frames.
    """
    n = len(arrays)
    size = face_size_crop(arrays)
    detected = arrays.landmarks + 0.5  # OpenCV pixel centres -> continuous pixels
    per_frame: dict[str, np.ndarray] = {}
    clip: dict[str, float | None] = {}
    for kind, coefficients in (("raw", arrays.raw), ("smoothed", arrays.smoothed)):
        points = model_landmarks(head, coefficients)
        if points is None:
            per_frame[f"landmark_error_{kind}"] = np.full(n, np.nan)
            per_frame[f"jitter_{kind}"] = np.full(n, np.nan)
            continue
        pixels = project(points, coefficients["cam"], arrays.crop224_from_crop)
        per_frame[f"landmark_error_{kind}"] = np.linalg.norm(pixels - detected, axis=-1).mean(-1) / size
        per_frame[f"jitter_{kind}"] = second_difference(pixels) / size
        per_frame[f"landmarks_{kind}"] = pixels
    have_landmarks = head.landmarks5 is not None
    error = per_frame["landmark_error_smoothed"]
    clip["landmark_error"] = float(error.mean()) if have_landmarks else None
    clip["landmark_error_raw"] = float(per_frame["landmark_error_raw"].mean()) if have_landmarks else None
    clip["landmark_error_p95"] = float(np.percentile(error, 95)) if have_landmarks else None
    clip["bad_frame_share"] = float((error > thresholds.landmark_error_frame).mean()) if have_landmarks else None
    inner = slice(1, -1) if n > 2 else slice(0, 0)
    for kind in ("raw", "smoothed"):
        jitter = per_frame[f"jitter_{kind}"][inner]
        clip[f"jitter_{kind}"] = float(jitter.mean()) if have_landmarks and jitter.size else (0.0 if have_landmarks else None)
    clip["jitter"] = clip["jitter_smoothed"]
    for kind, coefficients in (("raw", arrays.raw), ("smoothed", arrays.smoothed)):
        clip[f"pose_jitter_deg_{kind}"] = _mean_abs_second_difference(euler_degrees(coefficients["pose"][:, GLOBAL_ROTATION]))
        clip[f"jaw_jitter_deg_{kind}"] = _mean_abs_second_difference(jaw_degrees(coefficients["pose"]))
    source_side = ((arrays.box[:, 2] - arrays.box[:, 0]) + (arrays.box[:, 3] - arrays.box[:, 1])) / 2
    clip["face_size_px"] = float(np.median(source_side))
    clip["face_size_px_min"] = float(source_side.min())
    clip["detection_score"] = None if arrays.scores is None else float(arrays.scores.mean())
    if arrays.detected is not None:
        per_frame["bridged"] = bridged_frames(arrays.detected)
    clip["interpolated_share"] = None if arrays.detected is None else float(per_frame["bridged"].mean())
    shape = arrays.raw["shape"].astype(np.float64)
    clip["identity_spread"] = float(np.median(np.abs(shape - np.median(shape, axis=0)), axis=0).mean())
    tex = arrays.raw["tex"].astype(np.float64)
    clip["identity_spread_tex"] = float(np.median(np.abs(tex - np.median(tex, axis=0)), axis=0).mean())
    # A frame's badness: how far its landmark error and shake are towards their thresholds.
    if have_landmarks:
        badness = np.maximum(error / thresholds.landmark_error_frame, per_frame["jitter_smoothed"] / thresholds.jitter)
    else:
        badness = np.full(n, np.nan)
    per_frame["badness"] = badness
    per_frame["face_size"] = size
    return {"clip": clip, "frames": per_frame}


LANDMARK_METRICS = ("landmark_error", "bad_frame_share", "jitter")


def unmeasured(metrics: dict, head: HeadModel) -> dict[str, str]:
    """Each flagging metric that has no value, and why: what a reviewer needs to know to read a
    sheet whose figures are partly blank."""
    why = {}
    if head.landmarks5 is None:
        reason = (f"the head ({head.name}) has no landmarks: give export-deca --landmarks (DECA's "
                  "landmark_embedding.npy), or add a Face Mesh embedding with vtfset models embed-mesh")
        why.update({name: reason for name in LANDMARK_METRICS if metrics.get(name) is None})
    for name in ("detection_score", "interpolated_share"):
        if metrics.get(name) is None:
            why[name] = "no tracker arrays for the clip"
    return why


def flags(metrics: dict[str, float | None], thresholds: FlagThresholds) -> tuple[list[str], dict[str, float], float]:
    """Flags raised, each metric's ratio to its threshold (>= 1 flags it), and the suspicion score.

    The ratio is value / threshold; for metrics where lower is worse, threshold / value; for the
    detection score, its shortfall from 1 over the threshold's.

    Suspicion is the largest ratio: 1 or more means at least one flag, and clips sort by how far
    their worst metric is past (or short of) its threshold.
    """
    ratios: dict[str, float] = {}
    for flag in RENDER_FLAGS:
        name = flag.name
        threshold, value = getattr(thresholds, name), metrics.get(name)
        if value is None:
            continue
        if not np.isfinite(value):
            ratios[name] = MAX_RATIO  # a metric that cannot be measured sensibly is as suspicious as can be
        elif name in SHORTFALL:
            ratios[name] = min(float((1 - value) / (1 - threshold)), MAX_RATIO) if threshold < 1 else MAX_RATIO
        elif flag.worse == "below":
            ratios[name] = float(threshold / value) if value > 0 else MAX_RATIO
        else:
            ratios[name] = min(float(value / threshold), MAX_RATIO)
    raised = sorted(name for name, r in ratios.items() if r >= 1.0)
    suspicion = max(ratios.values()) if ratios else 0.0
    return raised, {k: round(v, 4) for k, v in sorted(ratios.items())}, round(suspicion, 4)


def choose_frames(badness: np.ndarray, sample: int, worst: int, min_gap: int) -> tuple[list[int], list[int]]:
    """Evenly spaced frames, and the worst frames by badness (none of them an evenly spaced one, and
    at least min_gap apart from each other, so one bad moment shows once); both sorted. A frame
    whose badness is NaN (unmeasured) is never called worst."""
    n = len(badness)
    even = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(sample, n))}) if sample > 0 else []
    chosen: list[int] = []
    for index in (int(i) for i in np.argsort(-badness, kind="stable")):
        if len(chosen) >= worst:
            break
        if np.isfinite(badness[index]) and index not in even and all(abs(index - c) >= min_gap for c in chosen):
            chosen.append(index)
    return even, sorted(chosen)
