"""The fit stage: the head's motion fitted to the dense face mesh, so that jaw, expression and pose
follow the face that Face Mesh (trained on real faces) sees, not only what the encoder regressed.

Per clip, starting from the encoder's coefficients, jaw, expression, global rotation and camera are
solved for over the whole clip at once: robust reprojection of the pack head's embedded Face Mesh
points against the mesh stage's points, region weights (lips high, the sliding outline low),
priors on expression and jaw, and a temporal term (vtfset/fit/solve.py; docs/fit.md). Frames the
mesh did not measure are carried by the temporal term. Shape is the clip's identity (the encoder's
median); tex, light and the detail code stay the encoder's. `fit.enabled = false` passes the
encoder's coefficients through unchanged.

Output `fitted.npz`: the contract's arrays (what smooth reads), the encoder's transforms, and
`residual_px` N (weighted mean point distance, 512-crop pixels; -1 where the mesh measured
nothing, and on every frame when the fit is off; the crop's diagonal, 724 px, where it measured but
the residual is not finite). Flags: RESIDUAL and DIVERGED below.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import TypedDict

import numpy as np

from ..encoder.contract import OUTPUTS as CONTRACT_OUTPUTS
from ..packs import MESH_EMBEDDING, EmbeddingError, PackError, load_pack, pack_head
from ..fit import FitConfig, fit_clip
from ..qa.flag import Flag
from ..runner import Budget, ConfigView, File, Item, ItemError, Resources, Result, Ship, Stage, StageRefused
from . import track

VERSION = "1"
OUTPUTS = {"coefficients": File("fitted.npz", "npz")}
RESIDUAL = Flag("fit_residual_high", "fit_residual_px", "fit.max_residual_px", "above",
                "the fitted head cannot explain Face Mesh's points (a face unlike the head model, bad points)")
DIVERGED = Flag("fit_diverged", None, None, None,
                "the fit ended worse than it started, or left the face model's range: the encoder's values ship")
# What every shard sample carries of the fit: its per-frame residual.
SHIPS = (Ship("fit_residual_px", "coefficients", "residual_px", (), "float32",
              "the fit's per-frame reprojection residual, 512-crop pixels; -1: Face Mesh did not measure the frame; "
              "724 (the crop's diagonal): measured, with no finite residual"),)
UNMEASURED = -1.0
# A measured frame whose residual is not finite (the fit, or the encoder it fell back to, put the
# points off any crop) is stored as the crop's diagonal: measured and as bad as a residual can be,
# not "not measured".
OFF_CROP_PX = float(np.hypot(512, 512))


class FitResult(TypedDict):
    """What the stages after fit (and the shards) read of a clip's record."""
    frames: int
    fps: float
    enabled: bool  # False: the encoder's motion went on unfitted
    flags: list


def prepare(config: ConfigView, workspace: Path) -> dict:
    """Refuse in seconds a pack whose head has no Face Mesh embedding to fit with."""
    if not config.fit.enabled:
        return {"enabled": False}
    try:
        pack = load_pack(config.encode.pack, need=("head",))
    except PackError as e:
        raise StageRefused(f"fit: {e}") from None
    if MESH_EMBEDDING not in pack.files:
        raise StageRefused(f"fit: the pack {pack.root} has no files.{MESH_EMBEDDING} (where Face Mesh's points sit on "
                           f"its head): make one with `vtfset models embed-mesh --pack {pack.root}`, or set "
                           "fit.enabled = false in the recipe")
    try:
        _head(str(pack.root))
    except EmbeddingError as e:
        raise StageRefused(f"fit: {e}") from None
    return {"enabled": True, "head": pack.files["head"][1], MESH_EMBEDDING: pack.files[MESH_EMBEDDING][1]}


@lru_cache(maxsize=2)
def _head(pack_root: str):
    """The pack's head with its embedding, once per worker process."""
    return pack_head(load_pack(pack_root, verify=False, need=("head", MESH_EMBEDDING)))


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def stored_residual(residual_px: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """The residual as shipped: UNMEASURED where Face Mesh measured nothing, OFF_CROP_PX where it
    did but the residual is not finite."""
    finite = np.isfinite(residual_px)
    return np.where(finite, residual_px, np.where(measured, OFF_CROP_PX, UNMEASURED)).astype(np.float32)


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    encoded, mesh, cfg = inputs["encode"], inputs["mesh"], config.fit
    raw = _arrays(encoded.path("coefficients"))
    coefficients = {name: raw[name] for name in CONTRACT_OUTPUTS}
    transforms = {k: v for k, v in raw.items() if k not in CONTRACT_OUTPUTS}
    with np.load(mesh.path("mesh")) as z:
        points, measured = z["landmarks"], z["measured"].astype(bool)
    n = len(coefficients["pose"])
    if len(points) != n:
        raise ItemError("frame_count_mismatch", f"{mesh.path('mesh')}: {len(points)} frames, "
                                                f"{encoded.path('coefficients')}: {n}")
    if not cfg.enabled:
        np.savez(out / OUTPUTS["coefficients"].name, **coefficients, **transforms,
                 residual_px=np.full(n, UNMEASURED, np.float32))
        return {"frames": n, "fps": encoded.result["fps"], "enabled": False, "flags": []}
    pack = load_pack(config.encode.pack, verify=False, need=("head", MESH_EMBEDDING))
    head = _head(str(pack.root))
    outcome = fit_clip(head, head.landmarks_mesh, coefficients, points, measured, raw["crop224_from_crop"], cfg)
    residual = stored_residual(outcome.residual_px, measured)
    np.savez(out / OUTPUTS["coefficients"].name, **outcome.coefficients, **transforms, residual_px=residual)
    figures = outcome.figures
    flags = []
    if figures["diverged"]:
        flags.append(DIVERGED.name)
    median = figures["residual_px"]["median"]
    if median is not None and median > cfg.max_residual_px:
        flags.append(RESIDUAL.name)
    return {**figures, "fps": encoded.result["fps"], "enabled": True, "flags": flags,
            MESH_EMBEDDING: pack.files[MESH_EMBEDDING][1]}


STAGE = Stage(name="fit", version=VERSION, run=run, result=FitResult, config=("encode",), settings=FitConfig,
              after=("mesh", "encode"), items=track.CLIPS, outputs=OUTPUTS, prepare=prepare, ships=SHIPS,
              resources=Resources(threads=1, memory_mb=1024), flags=(RESIDUAL, DIVERGED))
