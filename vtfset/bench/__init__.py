"""`vtfset bench ...`: speed, memory and accuracy figures, measured as ratios within one run.

This machine is shared and noisy, so every figure is the median of several repeats, and the parts
are timed in the same run as the whole they make up. docs/benchmarks.md reports the results.
One module per bench; common.py holds what they share.
"""

from __future__ import annotations

import json
from pathlib import Path

KINDS = ("media", "encoder", "accuracy", "render", "pipeline", "fit", "eval")


def main(kind: str, as_json: bool, folder: Path, repeats: int, encoder: str = "standin",
         precision: str = "fp32", corpus: Path | None = None) -> int:
    from .common import claim_folder

    if kind != "render":  # the render bench works in a temporary folder of its own
        claim_folder(folder)
    if kind == "eval":
        from .eval import bench_eval, eval_text

        result, text = bench_eval(folder, repeats=repeats), eval_text
    elif kind == "fit":
        from .fit import bench_fit, fit_text

        result, text = bench_fit(folder, corpus, repeats), fit_text
    elif kind == "pipeline":
        from .pipeline import bench_pipeline, pipeline_text

        result, text = bench_pipeline(folder, encoder, precision, repeats=repeats), pipeline_text
    elif kind == "accuracy":
        from .accuracy import accuracy_text, bench_accuracy

        result, text = bench_accuracy(folder), accuracy_text
    elif kind == "render":
        from .render import bench_render, render_text

        result, text = bench_render(), render_text
    elif kind == "encoder":
        from .encoder import bench_encoder, encoder_text

        result, text = bench_encoder(folder, repeats), encoder_text
    else:
        from .media import bench_media, media_text

        result, text = bench_media(folder, repeats), media_text
    print(json.dumps(result, indent=2) if as_json else text(result))
    if not as_json and folder.is_dir():  # the render bench works in a temporary folder of its own
        print(f"inputs and workspaces: {folder}")
    return 0
