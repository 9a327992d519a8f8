"""The review page's clip index and the early QA records, read from a workspace's finished items."""

from __future__ import annotations

from pathlib import Path

from . import view
from .identity import clip_flags, far_clips


def clips_index(workdir: str) -> list[dict]:
    from ..qa.errors import NoRenderRecords
    from ..qa.server import clip_entry

    workspace = view(workdir)
    renders = workspace.finished("render")
    if not renders:
        raise NoRenderRecords(f"{workdir}: no finished render records; run the pipeline through the render stage "
                              f"first (vtfset run ... --until render)")
    far = far_clips(r.result for r in workspace.finished("identity").values())
    crops = workspace.finished("crop")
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

    workspace = view(workdir)
    ran = {s.name for s in workspace.stages}
    results = {name: workspace.finished(name) if name in ran else {} for name in ("mesh", "fit", "agree")}
    clips = {c["id"]: c for r in workspace.finished("track").values() for c in r.result.get("clips", [])}
    return {clip: upstream_record(clips.get(clip, {}), crop.result,
                                  *(results[n][clip].result if clip in results[n] else {} for n in ("mesh", "fit", "agree")))
            for clip, crop in workspace.finished("crop").items()}
