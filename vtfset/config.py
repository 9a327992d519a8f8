"""The recipe's shared config sections, and how a recipe's TOML becomes sections.

The sections written here are those no one stage owns (runner, media, crop, sync); every other
section is a stage's own, declared beside its code (`Stage.settings`). vtfset/recipe.py joins them
with `assemble` into the recipe's PipelineConfig; recipes in pipelines/*.toml override the defaults.

A recipe is a TOML file with one table per section. Loading refuses unknown keys, wrong types and
out-of-range values (pydantic checks each section: vtfset/settings.py) with the file, the dotted
key, the value and what was expected, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import field
from pathlib import Path
from typing import Any

import pydantic

from .atomic import RECIPE_LIMIT, UnreadableFile, read_bounded
from .settings import ConfigError, field_meta, section, setting


@section
class RunnerConfig:
    workers: int = setting(0, "worker processes of the local executor; 0 = one per CPU core", min=0, max=1024,
                        speed=True)
    retries: int = setting(0, "extra attempts for an item that fails with an unexpected error", min=0, max=10)


@section
class MediaConfig:
    """The recipe's normalisation targets (the paper: 512x512 faces, 30 fps, 16 kHz audio)."""

    fps: float = setting(30.0, "frame rate every clip is resampled to", min=1.0, max=240.0)
    sample_rate: int = setting(16000, "audio sample rate of every clip (mono)", min=8000, max=96000)
    crop_size: int = setting(512, "side of the square face crop in pixels", min=64, max=2048)
    max_repeat_s: float = setting(0.5, "longest a source frame may be repeated to fill a gap in its timestamps; "
                                    "frames further into a gap are in no clip (reason timestamp_gap)",
                               min=0.0, max=60.0)
    max_repeated_share: float = setting(0.6, "drop a clip whose frames are mostly repeats of the frame before "
                                          "(reason mostly_repeated: a slide show or a frozen stream)",
                                     min=0.0, max=1.0)
    max_padded_audio_share: float = setting(0.5, "drop a clip whose audio is mostly silence padded in where the "
                                              "source has none (reason mostly_padded_audio)", min=0.0, max=1.0)


@section
class CropConfig:
    """The 512x512 face crops, their transforms, landmarks and audio (the crop stage)."""

    box_scale: float = setting(1.25, "crop side = mean face-box side x this (DECA's bbox mode)", min=0.5, max=4.0)
    centre_shift: float = setting(0.12, "crop centre moved down by this x the mean side (DECA)", min=-1.0, max=1.0)
    smooth_s: float = setting(0.2, "Gaussian sigma (seconds) smoothing the crop centre and size over time",
                           min=0.0, max=5.0)
    follow: float = setting(0.012, "high-frequency box motion (crop sides) above which the crop's smoothing narrows, "
                                "so it follows camera shake; 0 = always crop.smooth_s (docs/media.md)", min=0.0,
                         max=1.0)
    interpolation: str = setting("linear", "warp interpolation (DECA crops bilinearly; OpenCV's cubic warp is "
                                        "about 10x slower)", choices=("linear", "cubic", "lanczos"))
    crf: int = setting(18, "H.264 quality of the crop video (lower is better)", min=0, max=51)
    preset: str = setting("veryfast", "x264 speed preset", choices=("ultrafast", "superfast", "veryfast", "faster",
                                                                  "fast", "medium", "slow"))
    blur_face_px: int = setting(96, "the face is scaled to this side before its blur is measured, so blur is judged "
                                    "in face sizes", min=16, max=1024)
    blur_every: int = setting(10, "measure the blur on every n-th source frame of the clip", min=1, max=1000)
    max_blur: float = setting(0.65, "median blur of the face (Crete et al., 0 sharp to 1 blurred) above which the "
                                    "clip is flagged blurred_face", min=0.0, max=1.0)
    frozen_change: float = setting(0.3, "mean grey-level change of the face between source frames below which the "
                                        "picture counts as frozen", min=0.0, max=255.0)
    max_frozen_s: float = setting(0.25, "longest frozen span (seconds of source time) above which the clip is "
                                        "flagged frozen_picture", min=0.0, max=600.0)


# Sync thresholds, from the leave-one-out check on the real calibration clips (docs/qa-guide.md,
# `vtfset qa sync-model`): in-sync clips' peaks and confidences against those with another clip's audio.
MIN_CORRELATION = 0.15
MIN_CONFIDENCE = 1.0
MAX_OFFSET_S = 0.134  # four frames at 30 fps: in-sync real clips read up to about +-3.8


@section
class SyncConfig:
    """Audio-visual sync: the lips' shape against the audio through a learned CCA (the mesh stage;
    docs/media.md). Thresholds set on the real calibration set, leave-one-out (docs/qa-guide.md)."""

    model: str = setting("real", "\"real\" (bundled, trained on real calibration clips), \"synthetic\" (bundled, "
                                 "trained on the stand-in head's corpus) or a file from `vtfset qa sync-model --out`")
    max_lag_s: float = setting(0.5, "lags searched, +- seconds", min=0.05, max=5.0)
    envelope_s: float = setting(0.02, "window of the audio's RMS envelope kept in mesh.npz for plots, seconds",
                                min=0.005, max=1.0)
    min_overlap_s: float = setting(1.0, "fewest seconds of overlap a lag's correlation needs", min=0.1, max=60.0)
    min_correlation: float = setting(MIN_CORRELATION, "peak below which the clip has no sync (flag no_av_sync)",
                                     min=-1.0, max=1.0)
    min_confidence: float = setting(MIN_CONFIDENCE, "peak over the curve's median in robust spreads below which "
                                                    "the clip has no sync (flag no_av_sync)", min=0.0, max=100.0)
    max_offset_s: float = setting(MAX_OFFSET_S, "a best lag further from 0 flags av_offset", min=0.0, max=5.0)
    action: str = setting("keep", "a flagged clip is kept with its flag, or dropped (ItemError with the flag as its "
                                  "reason)", choices=("keep", "drop"))



# The sections no one stage owns: how the runner runs, the media targets every media stage shares,
# the crop's framing (which the encoder's pack is trained for) and the sync model (the mesh stage's
# thresholds, which `vtfset qa sync-model` also reads). Every other section is a stage's own
# (`Stage.settings`: e.g. the smooth stage's SmoothConfig in vtfset/smoothing.py), added after these
# in registry order by vtfset/recipe.py.
SECTIONS: tuple[tuple[str, type], ...] = (
    ("runner", RunnerConfig), ("media", MediaConfig), ("crop", CropConfig), ("sync", SyncConfig),
)


def assemble(owned: tuple[tuple[str, type], ...], module: str) -> type:
    """The recipe's config class: its top-level keys, then SECTIONS, then the stage-owned sections,
    a section like every other; `module` is where it is kept (so that pickle finds it)."""
    taken = {name for name, _ in SECTIONS}
    for name, cls in owned:
        if name in taken or not pydantic.dataclasses.is_pydantic_dataclass(cls):
            raise TypeError(f"stage-owned config section {name!r}: the name is taken or {cls!r} is no `section`")
        taken.add(name)
    top = [
        ("name", str, setting("custom", "recipe name, recorded in provenance")),
        ("description", str, setting("", "what this recipe is for")),
        ("stages", list, setting([], "the stages this recipe runs, in order (empty: every stage of the registry); "
                                     "checked before any work: unknown names, an `after` the list lacks or lists "
                                     "later are refused", names=True)),
    ]
    sections = [(name, cls, field(default_factory=cls)) for name, cls in SECTIONS + tuple(owned)]
    cls = type("PipelineConfig", (), {
        "__annotations__": {name: tp for name, tp, _ in top + sections},
        **{name: default for name, _, default in top + sections},
        "to_dict": lambda self: dataclasses.asdict(self),
        "__doc__": "Every setting of one recipe.", "__module__": module, "__qualname__": "PipelineConfig"})
    return section(cls)


def _interval(meta: dict) -> str:
    """A setting's range: [ ] bounds it may equal, ( ) bounds it may not, inf where it has none."""
    low = (f"[{meta['min']}" if meta.get("min") is not None
           else f"({meta['above']}" if meta.get("above") is not None else "(-inf")
    high = (f"{meta['max']}]" if meta.get("max") is not None
            else f"{meta['below']})" if meta.get("below") is not None else "inf)")
    return f"{low}, {high}"


def _expected(error: dict, meta: dict, tp: Any) -> str:
    """What a key accepts, in the words of docs/configuration.md's table, for a pydantic error."""
    kind = error["type"]
    if kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        return f"a value in {_interval(meta)}"
    if kind == "finite_number":
        return "finite numbers (no nan or inf)"
    if meta.get("choices") is not None:
        listed = ", ".join(map(repr, meta["choices"]))
        return f"a list of {listed}" if meta["list"] else f"one of {listed}"
    if meta.get("list"):
        return "a list of names (strings)" if meta.get("names") else "a list of numbers"
    if tp is dict:
        return "a table"
    return getattr(tp, "__name__", str(tp))


def build(cls: type, table: dict, where: str) -> Any:
    """A section from its TOML table, nested sections first; refused in one line (ConfigError)
    naming `where` + the dotted key, the value and what was expected."""
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key, expected one of {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in table.items():
        if pydantic.dataclasses.is_pydantic_dataclass(hints[name]):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}{name}: got {value!r}, expected a table of {name} settings")
            value = build(hints[name], value, f"{where}{name}.")
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except pydantic.ValidationError as e:
        error = e.errors()[0]
        name = error["loc"][0]
        if error["type"] == "missing":
            raise ConfigError(f"{where}{name}: missing, expected {_expected(error, {}, hints[name])}") from None
        value = table[name]
        expected = _expected(error, field_meta(cls).get(name, {}), typing.get_type_hints(cls)[name])
        shown = f"{value!r} ({type(value).__name__})" if error["type"].endswith("_type") else repr(value)
        raise ConfigError(f"{where}{name}: got {shown}, expected {expected}") from None
    check = getattr(obj, "_check", None)
    if check is not None:
        check(where)
    return obj


def read_toml(path: Path) -> dict:
    """A recipe file's table, or one line saying why it is none."""
    try:
        text = read_bounded(path, RECIPE_LIMIT).decode("utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the recipe ({e.strerror})") from None
    except UnreadableFile as e:
        raise ConfigError(str(e)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text recipe (byte {e.start} is not UTF-8); expected a TOML file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None


def resolve_paths(obj: Any, base: Path) -> Any:
    """Relative path keys made absolute against the recipe's folder, so a recipe means the same
    files from whatever directory it is run."""
    changes = {}
    meta = field_meta(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if pydantic.dataclasses.is_pydantic_dataclass(type(value)):
            changes[f.name] = resolve_paths(value, base)
        elif meta.get(f.name, {}).get("path_unless") is not None and value not in meta[f.name]["path_unless"]:
            target = Path(value).expanduser()
            changes[f.name] = str(target if target.is_absolute() else (base / target).resolve())
    return dataclasses.replace(obj, **changes)


def describe(defaults: Any, prefix: str = "") -> list[tuple[str, Any, dict]]:
    """(dotted key, default, declaration) for every key of a section and the sections in it, the
    defaults those of the section `defaults` (a nested section's may differ from its class's own:
    the trainer's two optimisers)."""
    rows = []
    meta = field_meta(type(defaults))
    for f in dataclasses.fields(defaults):
        value = getattr(defaults, f.name)
        if pydantic.dataclasses.is_pydantic_dataclass(type(value)):
            rows += describe(value, f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", value, meta[f.name]))
    return rows


def markdown_reference(cls: type) -> str:
    """The key table of a config class, as docs/configuration.md (the recipe's) and docs/trainer.md
    (the trainer's) have it (tests keep them identical)."""
    lines = ["| key | default | allowed | what it does |", "|---|---|---|---|"]
    for key, default, meta in describe(cls()):
        if meta.get("min") is not None and meta.get("max") is not None:
            allowed = f"{meta['min']} .. {meta['max']}"
        elif any(meta.get(bound) is not None for bound in ("min", "max", "above", "below")):
            allowed = _interval(meta)
        elif meta.get("choices"):
            allowed = "one of " + ", ".join(map(repr, meta["choices"]))
        else:
            allowed = ""
        speed = " (speed only: changing it reruns nothing)" if meta.get("speed") else ""
        lines.append(f"| `{key}` | `{default!r}` | {allowed} | {meta.get('help', '')}{speed} |")
    return "\n".join(lines)
