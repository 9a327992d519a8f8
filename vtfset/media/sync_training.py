"""The sync model's training and its check on real clips (`vtfset qa sync-model`).

Clips come from finished workspaces: each clip's Face Mesh points (the mesh stage) and its 16 kHz
audio (the crop stage). A folder of the user's own videos becomes such a workspace with
`scripts/calibrate.sh DIR W` (any recipe up to the mesh stage will do).

The check is leave-one-out: each clip is measured by a model trained on all the others, so no clip
judges a model that has seen it. Each clip is measured four ways: as it is (in sync), with its
audio `shift_s` late and `shift_s` early (the lag must move by the shift and raise av_offset), and
with another clip's audio (no_av_sync).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..settings import section, setting
from .audio import read_wav
from .sync import NO_SYNC, OFFSET, Features, SyncModel, SyncModelError, clip_features, judge, sync_curve, train

CASES = ("in_sync", "audio_late", "audio_early", "other_audio")


@section
class TrainingOptions:
    """`vtfset qa sync-model`'s options, range-checked like every setting."""

    components: int = setting(3, "canonical components used", min=1, max=16)
    ridge: float = setting(0.1, "ridge added to each side's covariance", min=0.0, max=100.0)
    shift: float = setting(0.2, "audio shift of the offset check, seconds", min=0.01, max=2.0)


@dataclass(frozen=True)
class Clip:
    id: str
    samples: np.ndarray
    rate: int
    points: np.ndarray
    valid: np.ndarray
    fps: float


def workspace_clips(workspaces: list) -> list[Clip]:
    """Every clip with a finished mesh and crop in the workspaces (views, vtfset.recipe.workspace_view),
    sorted by workspace and id."""
    clips = []
    for workspace in workspaces:
        crops = workspace.finished("crop")
        for item, mesh in sorted(workspace.finished("mesh").items()):
            if item not in crops:
                continue
            samples, rate = read_wav(crops[item].path("audio"))
            with np.load(mesh.path("mesh")) as z:
                points, valid = z["landmarks"].astype(np.float64), z["measured"].astype(bool)
            clips.append(Clip(item, samples, rate, points, valid, float(mesh.result["fps"])))
    return clips


def shifted(samples: np.ndarray, rate: int, seconds: float) -> np.ndarray:
    """The audio `seconds` later (earlier when negative), silence filling the gap, same length."""
    s = int(round(abs(seconds) * rate))
    silence = np.zeros(min(s, len(samples)), samples.dtype)
    if seconds >= 0:
        return np.concatenate([silence, samples[:len(samples) - len(silence)]])
    return np.concatenate([samples[len(silence):], silence])


def other_audio(clips: list[Clip], index: int) -> np.ndarray:
    """The next clip's audio, repeated or cut to this clip's length."""
    this, other = clips[index], clips[(index + 1) % len(clips)]
    return np.resize(other.samples, len(this.samples))


def _features(clip: Clip, features: Features, samples: np.ndarray | None = None):
    return clip_features(clip.samples if samples is None else samples, clip.rate, clip.points, clip.fps, features,
                         clip.valid)


def fit(clips: list[Clip], features: Features = Features(), components: int = 3, ridge: float = 0.1,
        info: dict | None = None) -> SyncModel:
    return train([_features(c, features) for c in clips], features, components, ridge, info)


def leave_one_out(clips: list[Clip], config, features: Features = Features(), components: int = 3,
                  ridge: float = 0.1, shift_s: float = 0.2) -> list[dict]:
    """Per clip and case: lag (frames), peak, confidence, flag, each from a model without the clip."""
    if len(clips) < 3:
        raise SyncModelError(f"{len(clips)} clips: a leave-one-out check needs at least 3")
    own = [_features(c, features) for c in clips]
    rows = []
    for i, clip in enumerate(clips):
        model = train([f for j, f in enumerate(own) if j != i], features, components, ridge)
        cases = {"in_sync": own[i],
                 "audio_late": _features(clip, features, shifted(clip.samples, clip.rate, shift_s)),
                 "audio_early": _features(clip, features, shifted(clip.samples, clip.rate, -shift_s)),
                 "other_audio": _features(clip, features, other_audio(clips, i))}
        row = {"clip": clip.id, "frames": len(clip.points), "fps": clip.fps}
        for case, (audio, lips) in cases.items():
            lags, curve = sync_curve(model, audio, lips, max(1, round(config.max_lag_s * clip.fps)),
                                     max(3, round(config.min_overlap_s * clip.fps)))
            row[case] = judge(lags, curve, clip.fps, config).record()
        rows.append(row)
    return rows


def summary(rows: list[dict], shift_s: float = 0.2) -> dict:
    """The figures issue 23 asks of a sync measure, as shares of the clips."""
    def share(test) -> float:
        return round(float(np.mean([bool(test(r)) for r in rows])), 3)

    def lag(r, case):
        value = r[case]["lag_frames"]
        return np.nan if value is None else value

    def moved(r, case, sign):  # within a frame of the shift (audio late: the mouth reads early)
        return abs(lag(r, case) + sign * shift_s * r["fps"]) <= 1

    return {
        "clips": len(rows),
        "in_sync_within_2_frames": share(lambda r: abs(lag(r, "in_sync")) <= 2),
        "in_sync_flagged": share(lambda r: r["in_sync"]["flag"] is not None),
        "audio_late_lag_within_1_frame": share(lambda r: moved(r, "audio_late", 1)),
        "audio_early_lag_within_1_frame": share(lambda r: moved(r, "audio_early", -1)),
        "audio_late_av_offset": share(lambda r: r["audio_late"]["flag"] == OFFSET),
        "audio_early_av_offset": share(lambda r: r["audio_early"]["flag"] == OFFSET),
        "other_audio_no_av_sync": share(lambda r: r["other_audio"]["flag"] == NO_SYNC),
        "other_audio_flagged": share(lambda r: r["other_audio"]["flag"] is not None),
    }


def distributions(rows: list[dict]) -> dict:
    """Percentiles of peak, confidence and |lag| per case: what thresholds are set from."""
    out = {}
    for case in CASES:
        out[case] = {}
        for key in ("correlation", "confidence", "lag_frames"):
            values = np.array([r[case][key] for r in rows if r[case][key] is not None], dtype=np.float64)
            if key == "lag_frames":
                values = np.abs(values)
            out[case]["abs_lag_frames" if key == "lag_frames" else key] = (
                {f"p{p}": round(float(np.percentile(values, p)), 3) for p in (5, 10, 50, 90, 95)} if len(values) else None)
    return out
