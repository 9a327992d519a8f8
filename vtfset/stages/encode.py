"""The encode stage: per-frame FLAME / DECA coefficients of one clip, from its 512 crops, through
the model pack's DECA-compatible ONNX encoder.

The crop stage already framed each face as DECA frames it (side = 1.25 x the face box, centre moved
down 0.12 x side), so DECA's 224 x 224 input is the 512 crop scaled by 224/512 (area filter): a fixed 3x3 transform,
kept with the per-frame source transform so that a projection in the 224 image maps back to the 512
crop and to the source frame. Frames stream from the crop video in batches; nothing holds a clip.

Output `coefficients.npz`: float32 `shape` N x 100, `tex` 50, `exp` 50, `pose` 6, `cam` 3,
`light` 27, `detail` 128; `crop224_from_crop` 3 x 3 and `crop224_from_source` N x 3 x 3.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import TypedDict

import numpy as np

from ..encoder.config import EncodeConfig
from ..encoder.contract import MAX_ABS_VALUE, ContractError, Encoder, first_implausible
from ..encoder.contract import OUTPUTS as CONTRACT_OUTPUTS
from ..encoder.frames import batches, prefetch
from ..packs import PackError, load_pack
from ..encoder.precision import effective
from ..geometry import rescale_transform
from ..lazy import lazy_module
from ..runner import Budget, ConfigView, File, Item, ItemError, Resources, Result, Stage, StageRefused
from . import track

av = lazy_module("av")

VERSION = "3"  # 2: crop224_from_crop (was crop224_from_crop512); 3: the pack in the record
OUTPUTS = {"coefficients": File("coefficients.npz", "npz")}


class EncodeResult(TypedDict):
    """What the stages after encode (and the shards) read of a clip's record."""
    frames: int
    fps: float
    pack: dict  # the pack's provenance: name, version, sha256 of the files used


def _role(precision: str) -> str:
    return "encoder_int8" if precision == "int8" else "encoder"


def _pack_and_precision(config: ConfigView, verify: bool = True):
    """The pack, and the precision its encoder runs at ("auto" resolved for this machine)."""
    asked = config.encode.precision
    pack = load_pack(config.encode.pack, verify=verify, need=(_role(asked),))
    return pack, effective(asked, "encoder_int8" in pack.files)


def prepare(config: ConfigView, workspace: Path) -> dict:
    """Refuse a damaged pack, a model that misses the contract, or a recipe that frames faces
    differently from how the pack's encoder was trained, before any clip runs."""
    try:
        pack, precision = _pack_and_precision(config)
    except PackError as e:
        raise StageRefused(f"encode: {e}") from None
    model = pack.path(_role(precision))
    try:
        Encoder.load(model, threads=1, half=precision == "fp16").try_once()
    except ContractError as e:
        raise StageRefused(f"encode: {e}") from None
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several unrelated types for bad files
        raise StageRefused(f"encode: onnxruntime cannot load {model}: {str(e).splitlines()[0][:300]}") from None
    recipe = {"box_scale": config.crop.box_scale, "centre_shift": config.crop.centre_shift}
    for key, value in recipe.items():
        if abs(pack.framing[key] - value) > 1e-9:
            raise StageRefused(f"encode: the pack {pack.root} was trained on crops with {key} = "
                               f"{pack.framing[key]}, but the recipe crops with crop.{key} = {value}; "
                               "use the pack's framing or a pack made for yours")
    # Only the files encode reads decide its staleness: a Face Mesh embedding added to the pack
    # (the fit stage's) reruns the fit, not every clip's encoder pass.
    # The precision run, not the one asked: "auto" on another CPU may run another model.
    return {"pack": pack.provenance(roles=(_role(precision),)), "precision": precision}


@lru_cache(maxsize=2)
def _encoder(path: str, threads: int, half: bool) -> Encoder:
    """One onnxruntime session per worker process, reused for every clip."""
    return Encoder.load(path, threads=threads, half=half)


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    crop = inputs["crop"]
    expected = crop.result["frames"]
    # prepare() verified the checksums in the parent; the workers need not hash the model again.
    pack, precision = _pack_and_precision(config, verify=False)
    path = pack.path(_role(precision))
    encoder = _encoder(str(path), config.encode.threads or budget.threads, precision == "fp16")
    parts: dict[str, list[np.ndarray]] = {name: [] for name in CONTRACT_OUTPUTS}
    n = 0
    video = crop.path("video")
    try:
        for images in prefetch(batches(video, config.encode.batch_size, threads=budget.threads)):
            values = encoder(images)
            wild = first_implausible(values)
            if wild is not None:
                name, frame, value = wild
                raise ItemError("non_finite", f"{video}: the encoder gave {name} = {value!r} at frame {n + frame}: "
                                              f"expected finite values within +-{MAX_ABS_VALUE:g}")
            for name, v in values.items():
                parts[name].append(v.astype(np.float32))
            n += len(images)
    except av.error.FFmpegError as e:
        raise ItemError("undecodable", f"{video}: the crop video does not decode after "
                                       f"{n} frames ({e})") from None
    if n != expected:
        raise ItemError("crop_ended_early", f"{video}: {n} frames decoded, the crop record "
                                            f"says {expected}")
    with np.load(crop.path("arrays")) as c:
        source_to_crop = c["transform"]
    s = rescale_transform(crop.result["size"])
    coefficients = {name: np.concatenate(v) for name, v in parts.items()}
    np.savez(out / OUTPUTS["coefficients"].name, **coefficients, crop224_from_crop=s,
             crop224_from_source=np.einsum("ij,njk->nik", s, source_to_crop))
    return {"frames": n, "fps": crop.result["fps"], "model": Path(encoder.path).name,
            "precision": precision, "pack": pack.provenance()}


STAGE = Stage(name="encode", version=VERSION, run=run,
              result=EncodeResult, config=("crop",), settings=EncodeConfig, after=("crop",),
              items=track.CLIPS, outputs=OUTPUTS, prepare=prepare,
              resources=Resources(threads=2, memory_mb=2048, gpu=True))
