"""The identity stage: a subject's FLAME identity (shape, tex) from all its clips.

Identity is a property of the person, not of the clip: the subject's identity is the median over its
clips' identities (each the median over the clip's frames, from smooth), and the spread is recorded.
A clip whose identity lies far from its subject's is flagged `identity_far`: a crop of the wrong
person or a mislabelled manifest row shows here, and the flag travels into QA, the shards and the
stats (vtfset/dataset/identity.py has the rule).
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

import numpy as np

from ..dataset.config import IdentityConfig
from ..dataset.identity import FLAG, identity_json, subject_identity
from ..qa.flag import Flag
from ..runner import Budget, ConfigView, File, Item, PerGroup, Result, Stage

VERSION = "1"
OUTPUTS = {"identity": File("identity.npz", "npz")}
FAR = Flag(FLAG, "identity_distance", "identity.flag_distance", "above",
           "the clip's identity lies far from its subject's other clips (the wrong person, a mislabelled row)")


class IdentityResult(TypedDict):
    """What the shards and the review page read of a subject's record."""
    clips: dict  # {clip id: {"distance", "flagged", ...}}


def run(item: Item, inputs: dict[str, dict[str, Result]], config: ConfigView, out: Path, budget: Budget) -> dict:
    clips = {}
    for clip, smoothed in inputs["smooth"].items():
        with np.load(smoothed.path("coefficients")) as z:
            clips[clip] = (z["identity_shape"], z["identity_tex"])
    result = subject_identity(clips, config.identity)
    np.savez(out / OUTPUTS["identity"].name, shape=result["shape"], tex=result["tex"],
             spread_shape=result["spread_shape"], spread_tex=result["spread_tex"])
    record = identity_json(result)
    for key in ("shape", "tex", "spread_shape", "spread_tex"):
        record.pop(key)  # in identity.npz
    return {"subject": item.id, **record}


STAGE = Stage(name="identity", version=VERSION, run=run,
              result=IdentityResult, settings=IdentityConfig, after=("smooth",),
              items=PerGroup("smooth", by="subject"), outputs=OUTPUTS, flags=(FAR,))
