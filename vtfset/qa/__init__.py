"""Quality review: the render stage's library (QA metrics, flags, contact sheets, trajectory plots,
overlay videos) and the review browser's (decision log, local web server).

    model = RenderModel.from_pack(load_pack("standin"))
    record = render_clip(ClipFiles(clip, crop_video, crop_arrays, raw, smoothed, audio), model, RenderConfig(), out)
    index = [clip_entry(clip, record, "render/" + clip)]
    serve(workspace_root, index, port=8765, reviewer="ana")
    lists = export(load_decisions(decisions_path(workspace_root)), clip_ids)

See docs/qa-guide.md.
"""

from importlib import import_module

# Where each public name lives. They load on first use (PEP 562), so that importing a light part
# of vtfset.qa (its metrics, the decision log) never loads the renderer, matplotlib or the server.
_EXPORTS = {
    "bench_render": ".bench", "FlagThresholds": ".config", "RenderConfig": ".config",
    **{name: ".decisions" for name in ("VERDICTS", "Decision", "DecisionError", "DecisionLogWarning",
                                       "append_decision", "decisions_path", "export", "load_decisions",
                                       "write_export")},
    "ClipFiles": ".inputs", "ClipInputError": ".inputs", "RenderModel": ".panels", "render_clip": ".render",
    **{name: ".errors" for name in ("ClipsIndexError", "NoRenderRecords")},
    **{name: ".server" for name in ("clip_entry", "make_server", "serve")},
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(_EXPORTS[name], __name__), name)
