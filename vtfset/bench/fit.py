"""`vtfset bench fit`: the fit stage's speed, and how far it moves the motion towards the face mesh.

Runs probe..encode (the recipe's stages up to the fit's inputs) on a corpus, then fits every clip
in this process, repeated, and reports:

- frames/s of the fit alone (one thread, the whole clip's solve), median over repeats;
- per clip and as medians: the correlation of the jaw's opening with Face Mesh's mouth opening,
  the encoder's raw jaw against the fitted one, and the yaw against the mesh's; the median
  reprojection residual (512-crop pixels) at the encoder's values and after the fit;
- on a synthetic corpus (one with truth/), the errors against the truth, encoder and fit.

The corpus is the synthetic one of `bench accuracy` by default, or any folder with a
manifest.csv (`--corpus DIR`): the real calibration videos of docs/fit.md are run this way.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..packs import load_pack, pack_head
from ..fit import fit_clip
from ..heads.layout import GLOBAL_ROTATION
from ..manifest import load_manifest
from ..pose import euler_degrees, jaw_degrees
from ..recipe import Recipe, finished
from ..runner import cores
from .common import BENCH_CORPUS, machine, run_workspace, step

CONTRACT = ("shape", "tex", "exp", "pose", "cam", "light", "detail")


def _r(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3 or a.std() == 0 or b.std() == 0:
        return None
    return round(float(np.corrcoef(a, b)[0, 1]), 3)


def bench_fit(folder: Path, corpus: Path | None = None, repeats: int = 3) -> dict:
    from ..synth.corpus import write_corpus

    if corpus is None:
        corpus = folder / "corpus"
        if not (corpus / "manifest.csv").is_file():
            step(f"writing the synthetic corpus {corpus}")
            write_corpus(corpus, BENCH_CORPUS)
    videos = load_manifest(corpus / "manifest.csv")
    config = Recipe.named("demo").config
    work = folder / f"work-{corpus.name}"
    run_workspace(config, videos, work, cores(), until="encode")
    head = pack_head(load_pack(config.encode.pack))
    fit_config = config.fit
    encoded, meshes = finished(work, "encode"), finished(work, "mesh")
    clips, seconds, frames = [], [], 0
    for n, (clip, result) in enumerate(sorted(encoded.items()), 1):
        step(f"timing the fit on {clip} ({n}/{len(encoded)})")
        with np.load(result.path("coefficients")) as z:
            raw = {k: z[k] for k in CONTRACT}
            transform = z["crop224_from_crop"]
        with np.load(meshes[clip].path("mesh")) as z:
            points, measured, mouth, angles = z["landmarks"], z["measured"].astype(bool), z["mouth"], z["head_angles"]
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            outcome = fit_clip(head, head.landmarks_mesh, raw, points, measured, transform, fit_config)
            times.append(time.perf_counter() - started)
        seconds.append(float(np.median(times)))
        frames += len(points)
        fitted = outcome.coefficients
        clips.append({
            "clip": clip, "frames": len(points),
            "jaw_mouth_r": {"encoder": _r(jaw_degrees(raw["pose"])[measured], mouth[measured]),
                            "fit": _r(jaw_degrees(fitted["pose"])[measured], mouth[measured])},
            "yaw_r": {"encoder": _r(euler_degrees(raw["pose"][:, GLOBAL_ROTATION])[measured, 1], angles[measured, 1]),
                      "fit": _r(euler_degrees(fitted["pose"][:, GLOBAL_ROTATION])[measured, 1], angles[measured, 1])},
            "residual_px": {"encoder": outcome.figures["residual_px"]["start_median"],
                            "fit": outcome.figures["residual_px"]["median"]},
            "diverged": outcome.figures["diverged"],
        })
    result = {"machine": machine(), "corpus": str(corpus), "clips": len(clips), "frames": frames,
              "fit_frames_per_s": round(frames / sum(seconds), 1) if seconds else None,
              "clips_detail": clips, "medians": _medians(clips)}
    if (corpus / "truth").is_dir():
        from .accuracy import workspace_errors

        run_workspace(config, videos, work, cores(), until="fit")
        result["truth"] = {"encoder": workspace_errors(work, corpus, "encode"),
                           "fit": workspace_errors(work, corpus, "fit")}
    return result


def _medians(clips: list[dict]) -> dict:
    out = {}
    for figure in ("jaw_mouth_r", "yaw_r", "residual_px"):
        for side in ("encoder", "fit"):
            values = [c[figure][side] for c in clips if c[figure][side] is not None]
            out[f"{figure} {side}"] = round(float(np.median(values)), 3) if values else None
    return out


def fit_text(result: dict) -> str:
    m = result["medians"]
    lines = [f"machine: {result['machine']}; {result['clips']} clips, {result['frames']} frames of {result['corpus']}",
             f"fit stage alone, one thread: {result['fit_frames_per_s']} frames/s",
             f"{'clip':<28}{'jaw~mouth r enc / fit':>24}{'yaw r enc / fit':>20}{'residual px enc / fit':>26}"]
    for c in result["clips_detail"]:
        cell = lambda f: f"{c[f]['encoder']} / {c[f]['fit']}"  # noqa: E731
        lines.append(f"{c['clip']:<28}{cell('jaw_mouth_r'):>24}{cell('yaw_r'):>20}{cell('residual_px'):>26}"
                     + ("  DIVERGED" if c["diverged"] else ""))
    lines.append(f"{'median':<28}{str(m['jaw_mouth_r encoder']) + ' / ' + str(m['jaw_mouth_r fit']):>24}"
                 f"{str(m['yaw_r encoder']) + ' / ' + str(m['yaw_r fit']):>20}"
                 f"{str(m['residual_px encoder']) + ' / ' + str(m['residual_px fit']):>26}")
    for side, errors in result.get("truth", {}).items():
        lines.append(f"against the truth, {side}: " + ", ".join(
            f"{k} {v['median']:.3f}" for k, v in errors.items()))
    return "\n".join(lines)
