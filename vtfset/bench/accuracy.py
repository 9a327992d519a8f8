"""Accuracy of the whole chain on the synthetic corpus: recovered vs true parameters after each stage.

`vtfset bench accuracy` renders a small synth corpus (stand-in heads talking, with per-frame truth),
runs probe..smooth on it (the fit stage on, and once off), and compares, per frame of every clip:

- global rotation and jaw rotation: geodesic angle between recovered and true rotation (degrees);
- expression: mean absolute error of the 50 coefficients;
- camera: the recovered camera (relative to the clip's 224 crop) re-expressed in the truth's box,
  then the projected head origin's distance from the truth's (source pixels) and the scale error.

The same corpus is run with the paper's causal window, its centred (zero-lag) variant and
Savitzky-Golay, and with the int8 encoder when the pack has one: only the stages whose config
changed rerun. A "constant mean" row scores the same frames against one guess for all of them (the
truth's mean rotation, jaw, expression and camera over the scored frames): the level an encoder
that saw nothing would reach, printed beside the encoder rows so every figure has its reference. The figures measure the stand-in encoder on stand-in heads, nothing about real faces.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..recipe import PipelineConfig, Recipe, finished, finished_outputs
from ..encoder.config import EncodeConfig
from ..geometry import camera_to_source_px, crop_squares_of
from ..heads.layout import GLOBAL_ROTATION, JAW_ROTATION
from ..manifest import load_manifest
from ..pose import geodesic_degrees
from ..runner import cores
from ..smoothing import SmoothConfig
from ..synth.corpus import CorpusConfig, write_corpus
from ..synth.truth import load_truth, rebox_camera
from .common import BENCH_CORPUS, machine, run_workspace, step


def clip_errors(arrays: dict[str, np.ndarray], truth: dict[str, np.ndarray], frame_index: np.ndarray,
                source_to_crop: np.ndarray, crop_size: int) -> dict[str, np.ndarray]:
    """Per-frame errors of one clip's coefficients against the truth frames they stand for."""
    t = {k: v[frame_index].astype(np.float64) for k, v in truth.items() if k in ("pose", "exp", "cam", "box")}
    pose = arrays["pose"].astype(np.float64)
    cam = rebox_camera(arrays["cam"], crop_squares_of(source_to_crop, crop_size), t["box"])
    return {
        "global_deg": geodesic_degrees(pose[:, GLOBAL_ROTATION], t["pose"][:, GLOBAL_ROTATION]),
        "jaw_deg": geodesic_degrees(pose[:, JAW_ROTATION], t["pose"][:, JAW_ROTATION]),
        "exp_mae": np.abs(arrays["exp"] - t["exp"]).mean(axis=1),
        "cam_origin_px": np.linalg.norm(camera_to_source_px(cam, t["box"]) - camera_to_source_px(t["cam"], t["box"]),
                                        axis=1),
        "cam_scale_rel": np.abs(cam[:, 0] / t["cam"][:, 0] - 1),
    }


def workspace_errors(workdir: Path, corpus: Path, stage: str) -> dict[str, dict[str, float]]:
    """Median and 90th percentile of every error over all frames of all clips, after `stage`."""
    errors: dict[str, list[np.ndarray]] = {}
    for z, truth, index, transform, size in _scored_clips(workdir, corpus, stage):
        for name, values in clip_errors(z, truth, index, transform, size).items():
            errors.setdefault(name, []).append(values)
    return _summary(errors)


def constant_mean_errors(workdir: Path, corpus: Path, stage: str = "encode") -> dict[str, dict[str, float]]:
    """The errors of one constant guess for every frame scored after `stage`: the truth's mean global
    rotation, jaw rotation, expression and camera (in the truth's box) over those frames."""
    frames = [{k: truth[k][index].astype(np.float64) for k in ("pose", "exp", "cam", "box")}
              for _, truth, index, _, _ in _scored_clips(workdir, corpus, stage)]
    if not frames:
        raise ValueError(f"{workdir}: no finished {stage} results to score a constant guess on")
    return constant_guess_errors(frames)


def constant_guess_errors(frames: list[dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Median and p90 errors of guessing, for every frame, the mean over all frames of the truth
    (per clip: pose, exp, cam N x ..., box N x 3); rotations are averaged as rotations."""
    every = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    guess = {"exp": every["exp"].mean(0), "cam": every["cam"].mean(0),
             "pose": np.concatenate([Rotation.from_rotvec(every["pose"][:, GLOBAL_ROTATION]).mean().as_rotvec(),
                                     Rotation.from_rotvec(every["pose"][:, JAW_ROTATION]).mean().as_rotvec()])}
    errors: dict[str, list[np.ndarray]] = {}
    for f in frames:
        n = len(f["exp"])
        cam = np.tile(guess["cam"], (n, 1))
        per_frame = {
            "global_deg": geodesic_degrees(np.tile(guess["pose"][:3], (n, 1)), f["pose"][:, :3]),
            "jaw_deg": geodesic_degrees(np.tile(guess["pose"][3:], (n, 1)), f["pose"][:, 3:]),
            "exp_mae": np.abs(guess["exp"] - f["exp"]).mean(axis=1),
            "cam_origin_px": np.linalg.norm(camera_to_source_px(cam, f["box"]) - camera_to_source_px(f["cam"], f["box"]),
                                            axis=1),
            "cam_scale_rel": np.abs(cam[:, 0] / f["cam"][:, 0] - 1),
        }
        for name, values in per_frame.items():
            errors.setdefault(name, []).append(values)
    return _summary(errors)


def _scored_clips(workdir: Path, corpus: Path, stage: str):
    """Per finished clip of `stage`: its coefficients, its video's truth, the truth frame of each grid
    frame, the crop transforms and the crop size."""
    tracks, crops = finished(workdir, "track"), finished(workdir, "crop")
    for clip, result in sorted(finished(workdir, stage).items()):
        crop = crops[clip]
        video = _video_of(tracks, clip)
        truth, _ = load_truth(corpus / "truth" / f"{video}.npz")
        track = tracks[video].result
        with np.load(crop.path("arrays")) as c, np.load(result.path("coefficients")) as z:
            # Grid frame k is the source frame on screen at origin + k / fps: the truth frame of that time.
            times = track["origin_s"] + c["frame_index"] / track["fps"]
            index = np.clip(np.searchsorted(truth["time"], times + 1e-6) - 1, 0, len(truth["time"]) - 1)
            yield dict(z), truth, index, c["transform"], crop.result["size"]


def _summary(errors: dict[str, list[np.ndarray]]) -> dict[str, dict[str, float]]:
    return {name: {"median": float(np.median(np.concatenate(v))), "p90": float(np.percentile(np.concatenate(v), 90))}
            for name, v in errors.items()}


def _video_of(tracks: dict, clip: str) -> str:
    for video, result in tracks.items():
        if any(c["id"] == clip for c in result.result["clips"]):
            return video
    raise KeyError(f"clip {clip}: no finished track lists it")


def bench_accuracy(folder: Path, corpus_config: CorpusConfig = BENCH_CORPUS) -> dict:
    from ..packs import PackError, load_pack
    from ..encoder.quantize import quantize_pack

    corpus = folder / "corpus"
    if not (corpus / "manifest.csv").is_file():
        step(f"writing the synthetic corpus {corpus}")
        write_corpus(corpus, corpus_config)
    videos = load_manifest(corpus / "manifest.csv")
    work = folder / "work"
    base = Recipe.named("demo").config
    results: dict[str, dict] = {}

    def run(config: PipelineConfig, smoothed: str, raw: str | None = None) -> None:
        """Run the pipeline (only stages whose config changed rerun) and score it; `raw` scores encode."""
        step(f"variant: {smoothed}")
        # Up to smooth: what is scored; the renders and shards after it would be remade for each variant.
        run_workspace(config, videos, work, cores(), until="smooth")
        if raw is not None:
            results[raw] = workspace_errors(work, corpus, "encode")
            if config.fit.enabled:
                results[raw.replace("encode", "fit")] = workspace_errors(work, corpus, "fit")
        results[f"smoothed: {smoothed}"] = workspace_errors(work, corpus, "smooth")

    run(base, "paper window t-3..t", raw="raw (encode)")
    baseline = constant_mean_errors(work, corpus)
    run(dataclasses.replace(base, smooth=dataclasses.replace(base.smooth, centred=True)), "centred window t-3..t+3")
    run(dataclasses.replace(base, smooth=SmoothConfig(method="savgol")), "Savitzky-Golay 7/2")
    try:
        pack = load_pack(base.encode.pack, need=("encoder_int8",))
    except PackError:  # quantise a copy: a benchmark does not change the pack it measures
        copy = folder / "pack-int8"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(load_pack(base.encode.pack).root, copy)
        pack = load_pack(quantize_pack(copy, finished_outputs(work, "crop", "video")).parent)
    run(dataclasses.replace(base, encode=EncodeConfig(pack=str(pack.root), precision="int8")),
        "paper window, int8", raw="raw (encode, int8)")
    # Last, as the fit reruns whenever it is switched: the encoder's motion smoothed, no fit.
    run(dataclasses.replace(base, fit=dataclasses.replace(base.fit, enabled=False)), "paper window, fit off")
    crops = finished(work, "crop")
    frames = sum(c.result["frames"] for c in crops.values())
    return {"machine": machine(), "corpus": str(corpus), "clips": len(crops),
            "frames": frames, "results": {"constant mean (no encoder)": baseline, **results},
            "exp_mae_over_constant_mean": {name: r["exp_mae"]["median"] / baseline["exp_mae"]["median"]
                                           for name, r in results.items()},
            "int8_added_global_deg": results["raw (encode, int8)"]["global_deg"]["median"]
            - results["raw (encode)"]["global_deg"]["median"]}


def accuracy_text(result: dict) -> str:
    lines = [f"machine: {result['machine']}; {result['clips']} clips, {result['frames']} frames of {result['corpus']}",
             f"{'':32}{'global deg':>16}{'jaw deg':>16}{'exp MAE':>16}{'origin px':>16}{'scale err':>16}",
             f"{'':32}" + "{:>16}".format("median / p90") * 5]
    for name, r in result["results"].items():
        cells = "".join(f"{r[k]['median']:>8.3f}/{r[k]['p90']:<7.3f}" for k in
                        ("global_deg", "jaw_deg", "exp_mae", "cam_origin_px", "cam_scale_rel"))
        lines.append(f"{name:<32}{cells}")
    ratio = result["exp_mae_over_constant_mean"]["smoothed: paper window t-3..t"]
    lines.append(f"expression MAE, the recipe over the constant mean: {ratio:.2f}")
    lines.append(f"int8 adds {result['int8_added_global_deg']:+.3f} degrees of median global rotation error")
    return "\n".join(lines)


