"""The evaluation metrics, on raw (unnormalised) motion, N x 184 per clip (data.py's layout).

- pose / mouth / detail error (the paper's Table 2 L2 errors): per frame the Euclidean norm of the
  difference over the group's channels, averaged over all frames of all clips.
  pose = global rotation (3, radians), mouth = jaw (3, radians) + expression (50), detail = 128.
  jaw is also reported alone (the part of the mouth the audio determines most directly), and
  `lips` = jaw + the stand-in head's mouth-region expression components (its EXPRESSION_NAMES 0-8,
  lips_part .. corners_down): a diagnostic for stand-in data only, where the other expression
  components (brows, eyes, a slow random drift) carry no audio information. On FLAME/DECA
  coefficients the components have no such names and `lips` means nothing.
- Frechet distance between Gaussians fitted to the predicted and the real frames (per-frame
  vectors of all 184 channels, each group divided by a scale, the training set's group RMS, so no
  group dominates by its units): ||mu_p - mu_r||^2 + Tr(S_p + S_r - 2 (S_p S_r)^(1/2)).
- diversity as in MotionDiffuse: the mean distance between the features of random pairs of
  sequences, the feature of a sequence being its per-channel mean and standard deviation over
  time (scaled as above). Real data's diversity is the reference: closer is better.
- audio-jaw correlation: Pearson correlation between the jaw opening (pose channel 3, the jaw's
  rotation about x) and the audio's RMS envelope per frame, pooled over clips, at the best lag in
  [0, max_lag_s] (the mouth follows the sound slightly late). Needs no external model.
"""

from __future__ import annotations

import numpy as np

from vtfset.trainer.data import GROUPS

JAW_OPEN_CHANNEL = 3
STANDIN_MOUTH_EXPRESSION = slice(GROUPS["exp"].start, GROUPS["exp"].start + 9)
METRIC_GROUPS = {"pose": [GROUPS["global"]], "mouth": [GROUPS["jaw"], GROUPS["exp"]], "jaw": [GROUPS["jaw"]],
                 "lips": [GROUPS["jaw"], STANDIN_MOUTH_EXPRESSION], "detail": [GROUPS["detail"]]}


def l2_errors(predicted: list[np.ndarray], real: list[np.ndarray]) -> dict[str, float]:
    out = {}
    for name, slices in METRIC_GROUPS.items():
        per_frame = []
        for p, r in zip(predicted, real):
            n = min(len(p), len(r))
            diff = np.concatenate([(p[:n, s] - r[:n, s]) for s in slices], 1)
            per_frame.append(np.linalg.norm(diff, axis=1))
        out[f"{name}_l2"] = float(np.mean(np.concatenate(per_frame)))
    return out


def group_scale(real: list[np.ndarray]) -> np.ndarray:
    """184 scales: each group's RMS deviation in the real data, so each group weighs about its share."""
    frames = np.concatenate(real).astype(np.float64)
    scale = np.empty(frames.shape[1])
    for s in GROUPS.values():
        scale[s] = max(float(np.sqrt(np.mean((frames[:, s] - frames[:, s].mean(0)) ** 2))), 1e-9)
    return scale


def frechet_distance(predicted: list[np.ndarray], real: list[np.ndarray], scale: np.ndarray) -> float:
    p = np.concatenate(predicted).astype(np.float64) / scale
    r = np.concatenate(real).astype(np.float64) / scale
    mu_p, mu_r = p.mean(0), r.mean(0)
    cov_p, cov_r = np.cov(p, rowvar=False), np.cov(r, rowvar=False)
    # The mean-motion baseline has zero covariance, and few frames make singular ones: nudge both
    # covariances off singularity (as FID implementations do). tr sqrt(A B) is the sum of the square
    # roots of the eigenvalues of A^1/2 B A^1/2, a symmetric matrix: two symmetric eigensolves, about
    # 3x faster than sqrtm of the non-symmetric product A B, and no complex round-off to drop.
    offset = np.eye(len(mu_p)) * 1e-6
    values, vectors = np.linalg.eigh(cov_p + offset)
    half = (vectors * np.sqrt(np.clip(values, 0, None))) @ vectors.T
    trace_root = np.sum(np.sqrt(np.clip(np.linalg.eigvalsh(half @ (cov_r + offset) @ half), 0, None)))
    return float(np.sum((mu_p - mu_r) ** 2) + np.trace(cov_p + cov_r) - 2 * trace_root)


def diversity(sequences: list[np.ndarray], scale: np.ndarray, pairs: int = 200, seed: int = 0) -> float:
    if len(sequences) < 2:
        return 0.0
    features = np.stack([np.concatenate([(s / scale).mean(0), (s / scale).std(0)]) for s in sequences])
    rng = np.random.default_rng(seed)
    a = rng.integers(len(features), size=pairs)
    b = (a + rng.integers(1, len(features), size=pairs)) % len(features)  # never a sequence with itself
    return float(np.mean(np.linalg.norm(features[a] - features[b], axis=1)))


def audio_jaw_correlation(motions: list[np.ndarray], envelopes: list[np.ndarray], fps: float,
                          max_lag_s: float = 0.2) -> tuple[float, float]:
    """(correlation, lag in s) of jaw opening with the audio envelope, pooled over clips, best lag."""
    best = (-1.0, 0.0)
    for lag in range(int(round(max_lag_s * fps)) + 1):
        jaw, level = [], []
        for m, e in zip(motions, envelopes):
            n = min(len(m), len(e))
            if n > lag + 1:
                jaw.append(m[lag:n, JAW_OPEN_CHANNEL])
                level.append(e[:n - lag])
        if not jaw:
            continue
        x, y = np.concatenate(jaw), np.concatenate(level)
        if np.ptp(x) == 0 or np.ptp(y) == 0:  # a constant (e.g. the mean-motion baseline) correlates with nothing
            r = 0.0
        else:
            r = float(np.corrcoef(x, y)[0, 1])
        if r > best[0]:
            best = (r, lag / fps)
    return best


def all_metrics(predicted: list[np.ndarray], real: list[np.ndarray], envelopes: list[np.ndarray],
                fps: float, scale: np.ndarray) -> dict[str, float]:
    out = l2_errors(predicted, real)
    out["frechet"] = frechet_distance(predicted, real, scale)
    out["diversity"] = diversity(predicted, scale)
    out["audio_jaw_r"], out["audio_jaw_lag_s"] = audio_jaw_correlation(predicted, envelopes, fps)
    return out
