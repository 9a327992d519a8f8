"""The shard stage: one split's clips as WebDataset shards (format: docs/data-format.md).

One sample per clip: metadata and provenance (.json), its 16 kHz audio (.flac), its per-frame
arrays (.npz: smoothed and raw coefficients, the subject's identity, crop transforms, landmarks),
optionally its 512 crops (.mp4). QA decides what enters: rejected clips never do, unreviewed ones
per `shard.include_unreviewed`. Shards are byte-reproducible (sorted members, fixed mtime and
owner), written under temporary names and renamed whole, so an interrupted stage leaves no
partial shard under a final name.
"""

from __future__ import annotations

from pathlib import Path
from typing import TypedDict

import numpy as np

from ..dataset.config import SampleConfig, ShardConfig
from ..dataset.format import SampleError, build_sample
from ..dataset.schema import COEFFICIENTS, RAW_PREFIX
from ..dataset.shards import ShardWriter, admit_clips, shard_order
from ..runner import DIR, Budget, ConfigView, File, Item, ItemError, Listed, Result, Stage
from ..dataset.identity import clip_flags

VERSION = "5"  # 5: `source` is the URL or file name, not a local path; 4: the fit (motion, declared arrays); 2: samples say whether they are synthetic; 3: audio-visual sync and encoder agreement
OUTPUTS = {"shards": File("shards", DIR)}
SYNTHETIC_LICENCE = "synthetic"
UPSTREAM = ("crop", "mesh", "encode", "fit", "smooth", "agree", "identity", "review", "split")


class ShardResult(TypedDict):
    """What the stats stage reads of a split's record."""
    shards: list
    qa: dict


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _sample(clip: Item, split: str, inputs: dict[str, dict[str, Result]], config: ConfigView) -> dict[str, bytes]:
    crop, encoded, smoothed = inputs["crop"][clip.id], inputs["encode"][clip.id], inputs["smooth"][clip.id]
    identity, review = inputs["identity"][clip.video.subject_id], inputs["review"][clip.id]
    flags = clip_flags(review.result["flags"], bool(identity.result["clips"].get(clip.id, {}).get("flagged")))
    meta = {
        "key": clip.id, "video_id": clip.video.video_id, "clip_id": clip.id, "subject": clip.video.subject_id,
        "split": split, "fps": crop.result["fps"], "sample_rate": crop.result["sample_rate"],
        "start_s": crop.result["start_s"], "end_s": crop.result["start_s"] + crop.result["seconds"],
        # Where the video came from, never the engineer's own path (which would also make a dataset's
        # bytes depend on the folder it was built from): the manifest's URL, else the file's name.
        "source": clip.video.source_url or Path(clip.video.path).name,
        "source_url": clip.video.source_url, "license": clip.video.license,
        "pack": encoded.result["pack"], "coefficients": "smoothed",
        # Whether the motion was fitted to the face mesh (the fit stage) or is the encoder's (fit off).
        "motion": "fit" if inputs["fit"][clip.id].result.get("enabled") else "encoder",
        # Generated video (vtfset synth) says so in its manifest licence; Table 1's in-the-wild column reads it.
        "synthetic": (clip.video.license or "").lower().startswith(SYNTHETIC_LICENCE),
        "fingerprints": {name: inputs[name][key].fingerprint for name, key in
                         (("crop", clip.id), ("encode", clip.id), ("smooth", clip.id),
                          ("identity", clip.video.subject_id), ("review", clip.id))},
        "qa": {"verdict": review.result["verdict"], "flags": sorted(flags),
               "suspicion": review.result["suspicion"]},
        # The mesh stage's audio-visual sync and the encoder's agreement with the mesh (docs/media.md).
        "sync": inputs["mesh"][clip.id].result["sync"],
        "agreement": {k: inputs["agree"][clip.id].result.get(k) for k in ("jaw", "yaw", "pitch")},
    }
    c, raw, smooth, ident = (_arrays(crop.path("arrays")), _arrays(encoded.path("coefficients")),
                             _arrays(smoothed.path("coefficients")), _arrays(identity.path("identity")))
    arrays = {**{name: smooth[name] for name in COEFFICIENTS}, **{RAW_PREFIX + name: raw[name] for name in COEFFICIENTS},
              "identity_shape": ident["shape"], "identity_tex": ident["tex"], "crop_transform": c["transform"],
              "landmarks": c["landmarks"]}
    mp4 = crop.path("video").read_bytes() if config.shard.include_video else None
    return build_sample(meta, crop.path("audio"), arrays, mp4, SampleConfig(audio_format=config.shard.audio_format),
                        declared=shipped(clip, inputs))


def shipped(clip: Item, inputs: dict[str, dict[str, Result]]) -> dict:
    """The arrays every upstream stage declares it ships (`Stage.ships`), read from this clip's outputs."""
    arrays = {}
    for stage, results in sorted(inputs.items()):
        result = results.get(clip.id)
        for ship in result.ships if result is not None else ():
            with np.load(result.path(ship.role)) as z:
                arrays[ship.member] = (z[ship.key], {"dtype": ship.dtype, "shape": list(ship.trailing),
                                                     "stage": stage})
    return arrays


def _enough(split: str, samples: int, verdicts: dict[str, str], config: ShardConfig, dropped: tuple = ()) -> None:
    """Refuse a split that would hold fewer than shard.min_samples clips, naming why: a trainer would
    find it empty, and `shards validate` would call it a problem, long after the review that did it."""
    if samples >= config.min_samples:
        return
    rejected = sorted(clip for clip, verdict in verdicts.items() if verdict == "rejected")
    left_out = [] if config.include_unreviewed else sorted(c for c, v in verdicts.items() if v == "unreviewed")
    why = [f"rejected in review: {', '.join(rejected)}" if rejected else "",
           f"unreviewed, left out by shard.include_unreviewed = false: {', '.join(left_out)}" if left_out else "",
           f"unreadable: {', '.join(d['clip'] for d in dropped)}" if dropped else ""]
    raise ItemError("split_too_small", f"split {split!r} would hold {samples} of its {len(verdicts)} clip(s), fewer "
                    f"than shard.min_samples = {config.min_samples} ({'; '.join(w for w in why if w)}): accept some "
                    "again in the review page (vtfset qa serve W) and rerun, or set shard.min_samples = 0")


def run(item: Item, inputs: dict[str, dict[str, Result]], config: ConfigView, out: Path, budget: Budget) -> dict:
    split = item.id
    members = {clip.id: clip for clip in item.members}
    verdicts = {clip: inputs["review"][clip].result["verdict"] for clip in members}
    admitted, qa = admit_clips(verdicts, config.shard.include_unreviewed)
    _enough(split, len(admitted), verdicts, config.shard)
    dropped = []
    folder = out / OUTPUTS["shards"].name
    with ShardWriter(folder, split, config.shard, paths_relative_to=out) as writer:
        for key in shard_order(admitted, config.shard.order_seed):
            try:
                sample = _sample(members[key], split, inputs, config)
            except SampleError as e:  # one clip's bad arrays never stop its split
                dropped.append({"clip": key, "reason": str(e)})
                continue
            writer.write(key, sample)
    _enough(split, sum(s.samples for s in writer.shards), verdicts, config.shard, dropped)
    shards = [{"path": f"{split}/{s.name}", "file": s.name, "split": split, "samples": s.samples, "bytes": s.bytes,
               "sha256": s.sha256, "subjects": s.subjects, "seconds": s.seconds, "frames": s.frames}
              for s in writer.shards]
    return {"split": split, "shards": shards, "samples": sum(s["samples"] for s in shards), "qa": qa,
            "dropped": dropped}


STAGE = Stage(name="shard", version=VERSION, run=run, result=ShardResult, settings=ShardConfig, after=UPSTREAM,
              items=Listed("split", "splits"), outputs=OUTPUTS)
