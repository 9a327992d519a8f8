"""The review page's clip index and the early QA records, read from a workspace's finished items.

Both take a workspace view (vtfset.recipe.workspace_view: anything with `ws`, `stages` and
`finished(stage)`), so this module needs nothing above the QA package.
"""

from __future__ import annotations

from ..dataset.identity import clip_flags, far_clips
from .errors import NoRenderRecords


def clips_index(workspace) -> list[dict]:
    from .server import clip_entry  # loaded when an index is made, so `vtfset --help` stays light

    workdir = workspace.ws.root
    renders = workspace.finished("render")
    if not renders:
        raise NoRenderRecords(f"{workdir}: no finished render records; run the pipeline through the render stage "
                              f"first (vtfset run ... --until render)")
    far = far_clips(r.result for r in workspace.finished("identity").values())
    crops = workspace.finished("crop")
    root = workdir.resolve()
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


def early_records(workspace) -> dict[str, dict]:
    """Each cropped clip's figures and flags from the stages run so far (track to agree)."""
    from .upstream import upstream_record

    ran = {s.name for s in workspace.stages}
    results = {name: workspace.finished(name) if name in ran else {} for name in ("mesh", "fit", "agree")}
    clips = {c["id"]: c for r in workspace.finished("track").values() for c in r.result.get("clips", [])}
    return {clip: upstream_record(clips.get(clip, {}), crop.result,
                                  *(results[n][clip].result if clip in results[n] else {} for n in ("mesh", "fit", "agree")))
            for clip, crop in workspace.finished("crop").items()}
