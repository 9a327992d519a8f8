"""The agree stage: does the encoder agree with an independent measurement of the same face?

The encoder's smoothed jaw opening is correlated with the mouth opening Face Mesh measured (the
mesh stage), and its head yaw and pitch with the mesh's geometric head pose. A pack whose encoder
was trained on other faces (the bundled stand-in on real video) or a broken export shows here on
its first clips: its jaw stops following the mouth although the head still turns. A correlation
says nothing when one side barely moves, so a figure is null below `agree.min_mouth_spread` /
`agree.min_angle_spread_deg` (the mesh's spread over the clip); a figure below its threshold flags
the clip (encoder_jaw_disagrees, encoder_pose_disagrees).

Output `agreement.json`: the figures, the spreads they were judged on, and the flags (the record
carries them too).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..qa.metrics import euler_degrees, jaw_degrees
from ..runner import Budget, ConfigView, File, Item, ItemError, Result, Stage
from . import track

VERSION = "1"
OUTPUTS = {"agreement": File("agreement.json", "json")}
JAW_FLAG, POSE_FLAG = "encoder_jaw_disagrees", "encoder_pose_disagrees"
ANGLES = {"pitch": 0, "yaw": 1}  # columns of euler_degrees and of the mesh's head_angles


def _correlation(encoder: np.ndarray, mesh: np.ndarray) -> float:
    """Pearson r; 0 for an encoder that does not move at all (only asked when the mesh moves)."""
    a, b = encoder - encoder.mean(), mesh - mesh.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return round(float((a * b).sum() / den), 4) if den > 0 else 0.0


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    mesh, smoothed, cfg = inputs["mesh"], inputs["smooth"], config.agree
    with np.load(mesh.path("mesh")) as z:
        measured, mouth, angles = z["measured"], z["mouth"].astype(np.float64), z["head_angles"].astype(np.float64)
    with np.load(smoothed.path("coefficients")) as z:
        pose = z["pose"].astype(np.float64)
    if len(pose) != len(mouth):
        raise ItemError("frame_count_mismatch", f"{smoothed.path('coefficients')}: {len(pose)} frames, "
                                                f"{mesh.path('mesh')}: {len(mouth)}")
    keep = measured.astype(bool)
    encoder_angles = euler_degrees(pose[:, :3])
    figures = {"frames": int(keep.sum())}
    spread = float(mouth[keep].std()) if keep.any() else 0.0
    figures["mouth_spread"] = round(spread, 4)
    figures["jaw"] = _correlation(jaw_degrees(pose)[keep], mouth[keep]) if spread >= cfg.min_mouth_spread else None
    for name, k in ANGLES.items():
        spread = float(angles[keep, k].std()) if keep.any() else 0.0
        figures[f"{name}_spread_deg"] = round(spread, 3)
        figures[name] = (_correlation(encoder_angles[keep, k], angles[keep, k])
                         if spread >= cfg.min_angle_spread_deg else None)
    flags = []
    if figures["jaw"] is not None and figures["jaw"] < cfg.min_jaw_correlation:
        flags.append(JAW_FLAG)
    if any(figures[n] is not None and figures[n] < getattr(cfg, f"min_{n}_correlation") for n in ANGLES):
        flags.append(POSE_FLAG)
    figures["flags"] = flags
    (out / OUTPUTS["agreement"].name).write_text(json.dumps(figures, indent=2) + "\n")
    return figures


STAGE = Stage(name="agree", version=VERSION, run=run, config=("agree",), after=("mesh", "smooth"),
              items=track.CLIPS, outputs=OUTPUTS)
