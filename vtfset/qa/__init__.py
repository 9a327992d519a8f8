"""Quality review: the render stage's library (QA metrics, flags, contact sheets, trajectory plots,
overlay videos) and the review browser's (decision log, local web server).

    model = RenderModel.from_pack(load_pack("standin"))
    record = render_clip(ClipFiles(clip, crop_video, crop_arrays, raw, smoothed, audio), model, RenderConfig(), out)
    index = [clip_entry(clip, record, "render/" + clip)]
    serve(workspace_root, index, port=8765, reviewer="ana")
    lists = export(load_decisions(decisions_path(workspace_root)), clip_ids)

See docs/qa-guide.md.
"""

from .bench import bench_render
from .config import FlagThresholds, RenderConfig
from .decisions import (VERDICTS, Decision, DecisionError, DecisionLogWarning, append_decision, decisions_path,
                        export, load_decisions, write_export)
from .inputs import ClipFiles, ClipInputError
from .panels import RenderModel
from .render import render_clip
from .server import ClipsIndexError, NoRenderRecords, clip_entry, make_server, serve

__all__ = [
    "VERDICTS", "ClipFiles", "ClipInputError", "ClipsIndexError", "Decision", "DecisionError", "DecisionLogWarning",
    "FlagThresholds", "RenderConfig", "RenderModel", "append_decision", "bench_render", "clip_entry",
    "decisions_path", "export", "load_decisions", "make_server", "render_clip", "serve", "write_export",
    "NoRenderRecords",
]
