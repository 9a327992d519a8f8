"""A subject's identity: FLAME shape and albedo (tex) agreed over all of the subject's clips.

Each clip brings its own identity (the median over its frames, from the smooth stage). The
subject's identity is the coefficient-wise median over its clips, so a minority of wrong clips
cannot move it. Its spread is the median absolute deviation (MAD) over clips, scaled by 1.4826 so
that it estimates a standard deviation when the clips scatter normally.

A clip's distance from its subject is the RMS of its deviation over the coefficients of a part
(shape 100, tex 50) divided by that part's within-subject scale: 1.4826 x the median of all
|clip - subject| deviations of the part (pooled over clips and coefficients, robust even with three
clips), never less than `spread_floor`. The clip's distance is the larger of the two parts'. A
genuine clip lies near 1; a clip of another person lies many scales away (the stand-in's identities
are drawn N(0, 0.8^2) per coefficient, so two people differ by about 1.1 RMS, against an encoder's
within-person scatter of a few hundredths). A clip further than `flag_distance` is flagged: a
wrong-person crop or a mislabelled manifest row shows here. With fewer than `min_clips` clips the
median cannot outvote a wrong clip, so nothing is flagged and the result says it was not assessable.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .config import IdentityConfig

MAD_TO_STD = 1.4826
FLAG = "identity_far"  # the QA flag a flagged clip carries into its sample's qa.flags and the stats
PARTS = ("shape", "tex")


def clip_identity(values: np.ndarray) -> np.ndarray:
    """A clip's identity from its per-frame coefficients (N x D; the median over frames) or as given (D)."""
    values = np.asarray(values, dtype=np.float64)
    return np.median(values, axis=0) if values.ndim == 2 else values


def subject_identity(clips: dict[str, tuple[np.ndarray, np.ndarray]],
                     config: IdentityConfig = IdentityConfig()) -> dict:
    """One subject's identity from its clips {clip_id: (shape, tex)} (per-frame N x D or per-clip D).

    Returns {"shape": float32 100, "tex": float32 50, "spread_shape": float32 100 (MAD over clips, as
    a std), "spread_tex": float32 50, "scale": {"shape": s, "tex": s} (the distance unit),
    "clips": {clip_id: {"distance", "distance_shape", "distance_tex", "rms_shape", "rms_tex",
    "flagged"}}, "flagged": [clip_id, ...], "n_clips": int, "assessable": bool}.
    """
    if not clips:
        raise ValueError("subject_identity: no clips")
    ids = sorted(clips)
    stacked = {}
    for p, part in enumerate(PARTS):
        rows = [clip_identity(clips[c][p]) for c in ids]
        widths = {row.shape for row in rows}
        if len(widths) != 1 or len(next(iter(widths))) != 1:
            raise ValueError(f"subject_identity: {part} of clips {ids} has shapes {[r.shape for r in rows]}, "
                             "expected one width")
        stacked[part] = np.stack(rows)
    assessable = len(ids) >= config.min_clips
    result: dict = {"n_clips": len(ids), "assessable": assessable, "scale": {}}
    distances = {part: None for part in PARTS}
    rms = {}
    for part in PARTS:
        x = stacked[part]
        median = np.median(x, axis=0)
        deviation = x - median
        result[part] = median.astype(np.float32)
        result[f"spread_{part}"] = (MAD_TO_STD * np.median(np.abs(deviation), axis=0)).astype(np.float32)
        scale = max(MAD_TO_STD * float(np.median(np.abs(deviation))), config.spread_floor)
        result["scale"][part] = scale
        rms[part] = np.sqrt(np.mean(deviation ** 2, axis=1))
        distances[part] = rms[part] / scale
    result["clips"], result["flagged"] = {}, []
    for i, clip in enumerate(ids):
        distance = float(max(distances[part][i] for part in PARTS))
        flagged = assessable and distance > config.flag_distance
        result["clips"][clip] = {"distance": distance, "flagged": bool(flagged),
                                 **{f"distance_{part}": float(distances[part][i]) for part in PARTS},
                                 **{f"rms_{part}": float(rms[part][i]) for part in PARTS}}
        if flagged:
            result["flagged"].append(clip)
    return result


def identity_json(result: dict) -> dict:
    """subject_identity's result with its arrays as lists, for a JSON record."""
    return {key: (value.tolist() if isinstance(value, np.ndarray) else value) for key, value in result.items()}


def far_clips(results: Iterable[dict]) -> set[str]:
    """The clips the identity stage flagged, from its finished subjects' results."""
    return {clip for result in results for clip, figures in result["clips"].items() if figures["flagged"]}


def clip_flags(flags: list[str], far: bool) -> list[str]:
    """A clip's flags as every reader sees them (the QA index, the shards): its review record's
    (QA and every stage before it), then the identity stage's."""
    return list(flags) + ([FLAG] if far and FLAG not in flags else [])
