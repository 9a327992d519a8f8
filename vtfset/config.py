"""Typed pipeline configuration: the defaults of every section, recipes in pipelines/*.toml override them.

The sections written here are the older stages'; a stage may declare its own section beside its code
(`Stage.settings`), and `assemble` joins both into the recipe's PipelineConfig.

A recipe is a TOML file with one table per section. Loading refuses unknown keys, wrong types and
out-of-range values with the file, the dotted key, the value and what was expected, so a typo never
silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .settings import ConfigError, setting

if TYPE_CHECKING:  # assembled in the stage registry, which imports this module's callers
    from .stages import PipelineConfig


@dataclass(frozen=True)
class RunnerConfig:
    workers: int = setting(0, "worker processes of the local executor; 0 = one per CPU core", min=0, max=1024,
                        speed=True)
    retries: int = setting(0, "extra attempts for an item that fails with an unexpected error", min=0, max=10)



@dataclass(frozen=True)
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



@dataclass(frozen=True)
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


@dataclass(frozen=True)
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
# the crop's framing (which the encoder's pack is trained for) and the sync model (the mesh stage's,
# also trained by `vtfset qa sync-model`). Every other section is a stage's own (`Stage.settings`:
# e.g. the smooth stage's SmoothConfig in vtfset/smoothing.py), added after these in registry order
# by vtfset/stages/__init__.py.
SECTIONS: tuple[tuple[str, type], ...] = (
    ("runner", RunnerConfig), ("media", MediaConfig), ("crop", CropConfig), ("sync", SyncConfig),
)


def assemble(owned: tuple[tuple[str, type], ...]) -> type:
    """The recipe's config class: its top-level keys, then SECTIONS, then the stage-owned sections.

    Its instances are frozen dataclasses like every section; it is `vtfset.config.PipelineConfig`
    (built once, on first use, from the stage registry)."""
    taken = {name for name, _ in SECTIONS}
    for name, cls in owned:
        if name in taken or not dataclasses.is_dataclass(cls):
            raise TypeError(f"stage-owned config section {name!r}: the name is taken or {cls!r} is no dataclass")
        taken.add(name)
    top = [
        ("name", str, setting("custom", "recipe name, recorded in provenance")),
        ("description", str, setting("", "what this recipe is for")),
        ("stages", list, setting([], "the stages this recipe runs, in order (empty: every stage of the registry); "
                                     "checked before any work: unknown names, an `after` the list lacks or lists "
                                     "later are refused", names=True)),
    ]
    sections = [(name, cls, field(default_factory=cls)) for name, cls in SECTIONS + tuple(owned)]
    cls = dataclasses.make_dataclass("PipelineConfig", top + sections, frozen=True,
                                     namespace={"to_dict": lambda self: dataclasses.asdict(self),
                                                "__doc__": "Every setting of one recipe."})
    cls.__module__ = __name__  # so that pickle finds it as vtfset.config.PipelineConfig
    return cls


def __getattr__(name: str) -> Any:
    if name == "PipelineConfig":  # assembled from the stage registry (PEP 562: built on first use)
        from .stages import PipelineConfig

        return PipelineConfig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(value: Any, tp: Any, f: dataclasses.Field, where: str) -> Any:
    """Coerce (int -> float only) and validate one scalar or list value against its field."""
    expected = _type_name(tp)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp in (int, float):
        ok = isinstance(value, tp) and not isinstance(value, bool)
    elif tp is list and f.metadata.get("names"):
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
        expected = "a list of names (strings)"
    elif tp is list and f.metadata.get("choices"):
        ok = isinstance(value, list) and all(v in f.metadata["choices"] for v in value)
        expected = f"a list of {', '.join(map(repr, f.metadata['choices']))}"
    elif tp is list:
        ok = isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        expected = "a list of numbers"
    else:
        ok = isinstance(value, tp)
    if not ok:
        raise ConfigError(f"{where}: got {value!r} ({type(value).__name__}), expected {expected}")
    numbers = value if tp is list and not (f.metadata.get("choices") or f.metadata.get("names")) else [value] if tp is float else []
    if any(not math.isfinite(v) for v in numbers):
        raise ConfigError(f"{where}: got {value!r}, expected finite numbers (no nan or inf)")
    lo, hi, choices = f.metadata.get("min"), f.metadata.get("max"), f.metadata.get("choices")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{where}: got {value!r}, expected a value in [{lo}, {hi}]")
    if choices is not None and tp is not list and value not in choices:
        raise ConfigError(f"{where}: got {value!r}, expected one of {', '.join(map(repr, choices))}")
    return value


def _build(cls: type, table: dict, where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key, expected one of {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in table.items():
        tp, key = hints[name], f"{where}{name}"
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: got {value!r}, expected a table of {name} settings")
            kwargs[name] = _build(tp, value, f"{key}.")
        else:
            kwargs[name] = _check_value(value, tp, fields[name], key)
    obj = cls(**kwargs)
    check = getattr(obj, "_check", None)
    if check is not None:
        check(where)
    return obj


def parse_config(table: dict, source: str = "<config>") -> PipelineConfig:
    from .stages import PipelineConfig

    return _build(PipelineConfig, table, f"{source}: ")


def load_config(path: str | Path) -> PipelineConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the recipe ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text recipe (byte {e.start} is not UTF-8); expected a TOML file") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return _resolve_paths(parse_config(table, str(path)), path.resolve().parent)


def _resolve_paths(obj: Any, base: Path) -> Any:
    """Relative path keys made absolute against the recipe's folder, so a recipe means the same
    files from whatever directory it is run."""
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            changes[f.name] = _resolve_paths(value, base)
        elif f.metadata.get("path_unless") is not None and value not in f.metadata["path_unless"]:
            target = Path(value).expanduser()
            changes[f.name] = str(target if target.is_absolute() else (base / target).resolve())
    return dataclasses.replace(obj, **changes)


def describe(cls: type | None = None, prefix: str = "") -> list[tuple[str, Any, dict]]:
    """(dotted key, default, field metadata) for every key (of the whole recipe by default)."""
    if cls is None:
        from .stages import PipelineConfig as cls
    rows = []
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            rows += describe(type(value), f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", value, f.metadata))
    return rows


def markdown_reference() -> str:
    """The key table of docs/configuration.md (a test keeps the two identical)."""
    lines = ["| key | default | allowed | what it does |", "|---|---|---|---|"]
    for key, default, meta in describe():
        if meta.get("min") is not None:
            allowed = f"{meta['min']} .. {meta['max']}"
        elif meta.get("choices"):
            allowed = "one of " + ", ".join(map(repr, meta["choices"]))
        else:
            allowed = ""
        speed = " (speed only: changing it reruns nothing)" if meta.get("speed") else ""
        lines.append(f"| `{key}` | `{default!r}` | {allowed} | {meta.get('help', '')}{speed} |")
    return "\n".join(lines)

