"""The agree stage: does the motion agree with an independent measurement of the same face?

The shipped motion's jaw opening (smoothed; the fit's when the fit stage is on) is correlated with the mouth opening Face Mesh measured (the
mesh stage), and its head yaw and pitch with the mesh's geometric head pose. A pack whose encoder
was trained on other faces (the bundled stand-in on real video) or a broken export shows here on
its first clips: its jaw stops following the mouth although the head still turns. A correlation
says nothing when one side barely moves, so a figure is null below `agree.min_mouth_spread` /
`agree.min_angle_spread_deg` (the mesh's spread over the clip); a figure below its threshold flags
the clip (encoder_jaw_disagrees, encoder_pose_disagrees: the names predate the fit; they judge the
shipped motion). The encoder's raw figures are kept beside them under `encoder`.

Output `agreement.json`: the figures, the spreads they were judged on, and the flags (the record
carries them too).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TypedDict

import numpy as np

from ..heads.layout import GLOBAL_ROTATION
from ..pose import euler_degrees, jaw_degrees
from ..qa.flag import Flag
from ..runner import Budget, ConfigView, File, Item, ItemError, Result, Stage
from ..settings import section, setting
from . import track


class AgreeResult(TypedDict):
    """What the shards and QA read of a clip's record: the shipped motion against the mesh."""
    jaw: float | None  # None: the mesh saw too little motion to judge
    yaw: float | None
    pitch: float | None
    flags: list


@section
class AgreeConfig:
    """The encoder against Face Mesh: jaw vs mouth opening, yaw/pitch vs the mesh's head pose (the agree stage)."""

    min_jaw_correlation: float = setting(0.3, "the shipped jaw's correlation with the mesh's mouth opening below which "
                                              "the clip is flagged encoder_jaw_disagrees (21 real clips: p10 0.33, "
                                              "median 0.79; a frozen jaw reads 0)", min=-1.0, max=1.0)
    min_yaw_correlation: float = setting(0.5, "yaw's correlation with the mesh's head pose below which the clip is "
                                           "flagged encoder_pose_disagrees", min=-1.0, max=1.0)
    min_pitch_correlation: float = setting(0.2, "the same for pitch, lower because the mesh's pitch rests on its depth "
                                             "estimate (r 0.33-0.91 on genuine synthetic clips)", min=-1.0, max=1.0)
    min_mouth_spread: float = setting(0.01, "the mesh's mouth opening must vary this much (std, in eye distances) for "
                                         "the jaw to be judged", min=0.0, max=1.0)
    min_angle_spread_deg: float = setting(3.0, "the mesh's yaw / pitch must vary this much (std, degrees) to be judged "
                                            "(its pitch wanders ~2.5 degrees on a still synthetic head)",
                                       min=0.0, max=90.0)


VERSION = "2"  # 2: the encoder's raw figures beside the shipped motion's
OUTPUTS = {"agreement": File("agreement.json", "json")}
JAW = Flag("encoder_jaw_disagrees", "encoder_jaw_r", "agree.min_jaw_correlation", "below",
           "the shipped jaw does not follow the mesh's mouth opening")
POSE = tuple(Flag("encoder_pose_disagrees", f"encoder_{angle}_r", f"agree.min_{angle}_correlation", "below",
                  f"the shipped head's {angle} does not follow the mesh's") for angle in ("yaw", "pitch"))
ANGLES = {"pitch": 0, "yaw": 1}  # columns of euler_degrees and of the mesh's head_angles


def _correlation(encoder: np.ndarray, mesh: np.ndarray) -> float:
    """Pearson r; 0 for an encoder that does not move at all (only asked when the mesh moves)."""
    a, b = encoder - encoder.mean(), mesh - mesh.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return round(float((a * b).sum() / den), 4) if den > 0 else 0.0


def _pose(result: Result) -> np.ndarray:
    with np.load(result.path("coefficients")) as z:
        return z["pose"].astype(np.float64)


def correlations(pose: np.ndarray, mouth: np.ndarray, angles: np.ndarray, keep: np.ndarray, cfg) -> dict:
    """Jaw vs mouth opening, pitch and yaw vs the mesh's; spreads judged; None where one side is still."""
    figures = {"frames": int(keep.sum())}
    spread = float(mouth[keep].std()) if keep.any() else 0.0
    figures["mouth_spread"] = round(spread, 4)
    figures["jaw"] = _correlation(jaw_degrees(pose)[keep], mouth[keep]) if spread >= cfg.min_mouth_spread else None
    model_angles = euler_degrees(pose[:, GLOBAL_ROTATION])
    for name, k in ANGLES.items():
        spread = float(angles[keep, k].std()) if keep.any() else 0.0
        figures[f"{name}_spread_deg"] = round(spread, 3)
        figures[name] = (_correlation(model_angles[keep, k], angles[keep, k])
                         if spread >= cfg.min_angle_spread_deg else None)
    return figures


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    mesh, smoothed, cfg = inputs["mesh"], inputs["smooth"], config.agree
    with np.load(mesh.path("mesh")) as z:
        measured, mouth, angles = z["measured"], z["mouth"].astype(np.float64), z["head_angles"].astype(np.float64)
    pose, raw = _pose(smoothed), _pose(inputs["encode"])
    for result, frames in ((smoothed, pose), (inputs["encode"], raw)):
        if len(frames) != len(mouth):
            raise ItemError("frame_count_mismatch", f"{result.path('coefficients')}: {len(frames)} frames, "
                                                    f"{mesh.path('mesh')}: {len(mouth)}")
    keep = measured.astype(bool)
    # The motion that ships (smoothed, fitted when the fit is on) is judged; the encoder's own
    # figures stand beside it, so a reviewer sees what the fit changed.
    figures = correlations(pose, mouth, angles, keep, cfg)
    encoder = correlations(raw, mouth, angles, keep, cfg)
    figures["encoder"] = {k: encoder[k] for k in ("jaw", *ANGLES)}
    flags = []
    if figures["jaw"] is not None and figures["jaw"] < cfg.min_jaw_correlation:
        flags.append(JAW.name)
    if any(figures[n] is not None and figures[n] < getattr(cfg, f"min_{n}_correlation") for n in ANGLES):
        flags.append(POSE[0].name)
    figures["flags"] = flags
    (out / OUTPUTS["agreement"].name).write_text(json.dumps(figures, indent=2) + "\n")
    return figures


STAGE = Stage(name="agree", version=VERSION, run=run,
              result=AgreeResult, settings=AgreeConfig, after=("mesh", "encode", "smooth"),
              items=track.CLIPS, outputs=OUTPUTS, flags=(JAW, *POSE))
