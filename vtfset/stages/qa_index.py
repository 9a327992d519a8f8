"""The review page's clip index and the early QA records, read from a workspace's finished items."""

from __future__ import annotations

from pathlib import Path

from ..runner.session import load_workspace
from . import finished, recipe_stages
from .identity import clip_flags, far_clips


def clips_index(workdir: str) -> list[dict]:
    from ..qa.errors import NoRenderRecords
    from ..qa.server import clip_entry

    renders = finished(workdir, "render")
    if not renders:
        raise NoRenderRecords(f"{workdir}: no finished render records; run the pipeline through the render stage "
                              f"first (vtfset run ... --until render)")
    far = far_clips(r.result for r in finished(workdir, "identity").values())
    crops = finished(workdir, "crop")
    root = Path(workdir).resolve()
    index = []
    for clip, result in sorted(renders.items()):
        entry = clip_entry(clip, result.result, str(result.dir.relative_to(root)), result.result.get("subject"))
        if "video" not in entry and clip in crops:  # no overlay video: the crop and its sound instead
            entry["crop_video"] = str(crops[clip].path("video").relative_to(root))
            audio = crops[clip].path("audio")
            if audio.is_file():
                entry["audio"] = str(audio.relative_to(root))
        entry["flags"] = clip_flags(entry.get("flags", []), clip in far)  # the subject's other clips disagree
        index.append(entry)
    return index


def early_records(workdir: str) -> dict[str, dict]:
    """Each cropped clip's figures and flags from the stages run so far (track to agree)."""
    from ..qa.upstream import upstream_record

    config = load_workspace(workdir)[1]
    ran = {s.name for s in recipe_stages(config)}
    results = {name: finished(workdir, name) if name in ran else {} for name in ("mesh", "fit", "agree")}
    clips = {c["id"]: c for r in finished(workdir, "track").values() for c in r.result.get("clips", [])}
    return {clip: upstream_record(clips.get(clip, {}), crop.result,
                                  *(results[n][clip].result if clip in results[n] else {} for n in ("mesh", "fit", "agree")))
            for clip, crop in finished(workdir, "crop").items()}
