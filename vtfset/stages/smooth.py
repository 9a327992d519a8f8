"""The smooth stage: per-frame coefficients (the fit stage's, or the encoder's passed through it) jitter; the recipe replaces each frame t by a weighted
average over a sliding window (the paper: frames t-3..t), per parameter group, and takes the clip's
identity as the median over its frames. The filters themselves are in vtfset/smoothing.py.

Output `smoothed.npz`: the contract's arrays, smoothed, with shape and tex replaced by the clip's
identity on every frame, plus `identity_shape` and `identity_tex`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

import numpy as np

from ..runner import Budget, ConfigView, File, Item, ItemError, Result, Stage
from ..smoothing import SmoothConfig, clip_identity, smooth
from . import track

VERSION = "1"
OUTPUTS = {"coefficients": File("smoothed.npz", "npz")}


class SmoothResult(TypedDict):
    frames: int


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    fitted, cfg = inputs["fit"], config.smooth
    source = fitted.path("coefficients")
    with np.load(source) as z:
        coefficients = {k: z[k] for k in z.files if k != "residual_px"}
    n = len(coefficients["pose"])
    if n == 0:
        raise ItemError("empty_clip", f"{source}: no frames")
    smoothed, figures = smooth(coefficients, cfg)
    ident, spread = clip_identity(coefficients)
    for key, value in ident.items():
        smoothed[key] = np.repeat(value[None], n, axis=0)
    np.savez(out / OUTPUTS["coefficients"].name, **smoothed, identity_shape=ident["shape"],
             identity_tex=ident["tex"])
    lag = max(f["lag_frames"] for f in figures.values())
    return {"frames": n, "method": cfg.method, "lag_frames": lag, "lag_ms": 1000 * lag / fitted.result["fps"],
            "jitter": figures, "identity_spread": spread}


STAGE = Stage(name="smooth", version=VERSION, run=run, result=SmoothResult, settings=SmoothConfig, after=("fit",),
              items=track.CLIPS, outputs=OUTPUTS)
