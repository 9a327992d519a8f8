"""Smoothing: raw per-frame coefficients jitter; the recipe replaces each frame t by a weighted
average over a sliding window (the paper: frames t-3..t), per parameter group.

- Vector groups (exp, detail, cam, light) are averaged component-wise.
- Rotation groups (global pose, jaw) are averaged as rotations: the weighted quaternion mean
  (the principal eigenvector of sum w q q^T), which is insensitive to the sign ambiguity of
  quaternions and to the axis-angle wrap at 180 degrees, where averaging axis-angle numbers fails.
- Windows stop at the clip's edges: the first frames average the frames they have, with the weights
  of those frames renormalised.
- Identity (shape, tex) is a per-person constant: the clip's median replaces the per-frame values,
  and the spread (median absolute deviation) is recorded.

Each group may have its own weights over the window (`smooth.weights_<group>`). Jitter figures per
clip and group: mean absolute second difference before and after, and the lag the filter
introduces (minus its weighted mean offset, in frames; the record's `lag_frames` is the largest).
"""

from __future__ import annotations

import math

import numpy as np

from .heads.layout import GLOBAL_ROTATION, JAW_ROTATION
from .settings import ConfigError, section, setting

VECTOR_GROUPS = ("exp", "detail", "cam", "light")
ROTATION_GROUPS = {"global": GLOBAL_ROTATION, "jaw": JAW_ROTATION}  # within `pose`
GROUPS = tuple(ROTATION_GROUPS) + VECTOR_GROUPS
IDENTITY = ("shape", "tex")


@section
class SmoothConfig:
    """The paper smooths each frame t with a weighted average of frames t-3..t."""

    offsets: list = setting([-3, -2, -1, 0], "frame offsets of the window relative to t (integers)")
    weights: list = setting([0.1, 0.2, 0.3, 0.4], "weight of each offset (normalised over the frames a clip has)")
    # Per-group weights over the same offsets; empty = `weights`.
    weights_global: list = setting([], "weights for the global rotation (empty: smooth.weights)")
    # The jaw moves at the syllable rate, and a causal window's lag costs it more than its noise
    # reduction gains (docs/benchmarks.md): by default it is left as the encoder gives it.
    weights_jaw: list = setting([0.0, 0.0, 0.0, 1.0], "weights for the jaw rotation (empty: smooth.weights)")
    weights_exp: list = setting([], "weights for the expression (empty: smooth.weights)")
    weights_detail: list = setting([], "weights for the detail code (empty: smooth.weights)")
    weights_cam: list = setting([], "weights for the camera (empty: smooth.weights)")
    weights_light: list = setting([], "weights for the light (empty: smooth.weights)")
    centred: bool = setting(False, "mirror the window into a zero-lag one (t-3..t+3 for the default)")
    method: str = setting("weighted", "the paper's weighted window, or Savitzky-Golay for comparison",
                       choices=("weighted", "savgol"))
    savgol_length: int = setting(7, "Savitzky-Golay window length in frames (odd)", min=3, max=301)
    savgol_order: int = setting(2, "Savitzky-Golay polynomial order", min=0, max=10)
    groups: list = setting(list(GROUPS), "parameter groups to smooth", choices=GROUPS)

    def weights_for(self, group: str) -> list:
        return getattr(self, f"weights_{group}") or self.weights

    def _check(self, where: str) -> None:
        if any(not isinstance(o, int) for o in self.offsets):
            raise ConfigError(f"{where}offsets: got {self.offsets}, expected integer frame offsets")
        if len(set(self.offsets)) != len(self.offsets):
            raise ConfigError(f"{where}offsets: got {self.offsets}, expected each offset once")
        if self.savgol_length % 2 == 0:
            raise ConfigError(f"{where}savgol_length: got {self.savgol_length}, expected an odd length")
        if self.savgol_order >= self.savgol_length:
            raise ConfigError(f"{where}savgol_order: got {self.savgol_order}, expected below savgol_length "
                              f"({self.savgol_length})")
        for key in ("weights", *(f"weights_{group}" for group in GROUPS)):
            weights = getattr(self, key)
            if key != "weights" and not weights:
                continue
            if len(self.offsets) != len(weights) or not self.offsets:
                raise ConfigError(f"{where}{key}: got {len(weights)} weights for {len(self.offsets)} offsets, "
                                  "expected one weight per offset")
            if any(w < 0 for w in weights) or not 0 < sum(weights) < math.inf:
                raise ConfigError(f"{where}{key}: got {weights}, expected non-negative weights with a positive sum")


def window(offsets: list[int], weights: list[float], centred: bool) -> tuple[np.ndarray, np.ndarray]:
    """The filter's offsets and weights; `centred` mirrors a causal window into a zero-lag one."""
    o, w = np.asarray(offsets, int), np.asarray(weights, float)
    if centred:
        past = o < 0
        o, w = np.concatenate([o, -o[past]]), np.concatenate([w, w[past]])
    return o, w


def lag_frames(offsets: np.ndarray, weights: np.ndarray) -> float:
    """How many frames the filter output trails its input: minus the weighted mean offset."""
    return float(-(offsets * weights).sum() / weights.sum())


def _window_mean(x: np.ndarray, offsets: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """out[t] = sum_k w_k x[t + o_k] / sum_k w_k over the offsets that land inside the clip.

    Sums shifted copies in the window's order, element by element, rather than multiplying by an
    n x n weight matrix: BLAS splits a matrix product differently with its thread count, which
    made the bytes differ between executors (Ray's one-thread workers against two-thread local
    ones, about 1e-9); element-wise sums in a fixed order give the same bytes everywhere."""
    n = len(x)
    total = np.zeros(x.shape, dtype=np.float64)
    norm = np.zeros(n, dtype=np.float64)
    for o, wt in zip(offsets.tolist(), weights.tolist()):
        first, last = max(0, -o), min(n, n - o)  # frames t whose t + o is inside
        if first >= last:
            continue
        total[first:last] += wt * x[first + o:last + o]
        norm[first:last] += wt
    shape = (n,) + (1,) * (x.ndim - 1)
    return total / np.where(norm > 0, norm, 1).reshape(shape)


def smooth_vectors(x: np.ndarray, offsets: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted sliding average of N x D values, clipped at the clip's edges."""
    return _window_mean(x.astype(np.float64), offsets, weights).astype(x.dtype)


def smooth_rotations(rotvecs: np.ndarray, offsets: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted sliding mean of N x 3 axis-angle rotations, as rotations."""
    n = len(rotvecs)
    if n == 0:
        return rotvecs
    from scipy.spatial.transform import Rotation  # scipy loads with the first clip, not with vtfset
    q = Rotation.from_rotvec(rotvecs.astype(np.float64)).as_quat()
    m = _window_mean(q[:, :, None] * q[:, None, :], offsets, weights)  # one 4x4 per frame
    _, vectors = np.linalg.eigh(m)
    mean = Rotation.from_quat(vectors[:, :, -1]).as_rotvec()
    # An axis-angle rotation has a second spelling, angle - 2 pi about the same axis; keep whichever
    # is nearer the raw value, so a head turning through 180 degrees gives no artificial jump.
    angle = np.linalg.norm(mean, axis=1, keepdims=True)
    alt = mean * (angle - 2 * np.pi) / np.where(angle > 0, angle, 1)
    nearer = np.linalg.norm(alt - rotvecs, axis=1) < np.linalg.norm(mean - rotvecs, axis=1)
    mean = np.where(nearer[:, None], alt, mean)
    return mean.astype(rotvecs.dtype)


def savgol(x: np.ndarray, length: int, order: int) -> np.ndarray:
    """Savitzky-Golay smoothing (the standard alternative the docs compare with)."""
    if len(x) <= order + 1:
        return x
    length = min(length, len(x) if len(x) % 2 else len(x) - 1)
    from scipy.signal import savgol_filter
    return savgol_filter(x.astype(np.float64), length, min(order, length - 1), axis=0, mode="interp").astype(x.dtype)


def jitter(x: np.ndarray) -> float:
    """Mean absolute second difference per frame and component."""
    return float(np.abs(np.diff(x.astype(np.float64), 2, axis=0)).mean()) if len(x) > 2 else 0.0


def group_values(coefficients: dict[str, np.ndarray], group: str) -> np.ndarray:
    if group in ROTATION_GROUPS:
        return coefficients["pose"][:, ROTATION_GROUPS[group]]
    return coefficients[group]


def smooth(coefficients: dict[str, np.ndarray], cfg) -> tuple[dict[str, np.ndarray], dict]:
    """Smoothed copies of the coefficient arrays and the jitter figures, for one clip."""
    out = {k: v.copy() for k, v in coefficients.items()}
    figures = {}
    for group in GROUPS:
        offsets, weights = window(cfg.offsets, cfg.weights_for(group), cfg.centred)
        raw = group_values(coefficients, group)
        if group not in cfg.groups:
            smoothed = raw
        elif cfg.method == "savgol":
            smoothed = savgol(raw, cfg.savgol_length, cfg.savgol_order)
        elif group in ROTATION_GROUPS:
            smoothed = smooth_rotations(raw, offsets, weights)
        else:
            smoothed = smooth_vectors(raw, offsets, weights)
        if group in ROTATION_GROUPS:
            out["pose"][:, ROTATION_GROUPS[group]] = smoothed
        else:
            out[group] = smoothed
        before, after = jitter(raw), jitter(smoothed)
        lag = lag_frames(offsets, weights) if cfg.method == "weighted" and group in cfg.groups else 0.0
        figures[group] = {"jitter_raw": before, "jitter_smoothed": after,
                          "ratio": after / before if before > 0 else 1.0, "lag_frames": lag}
    return out, figures


def clip_identity(coefficients: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict]:
    """The clip's identity (median over frames) and its spread (median absolute deviation)."""
    values, spread = {}, {}
    for key in IDENTITY:
        x = coefficients[key].astype(np.float64)
        median = np.median(x, axis=0)
        values[key] = median.astype(np.float32)
        spread[key] = float(np.median(np.abs(x - median), axis=0).mean())
    return values, spread
