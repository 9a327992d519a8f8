"""How a config section and its keys are declared: a `section` of `setting` fields, each with its
default, one line of help and the values it may take, validated by pydantic.

A leaf module, so that a stage can declare its own section beside its code without importing the
recipe machinery (vtfset/config.py builds sections from TOML tables and words pydantic's errors;
vtfset/recipe.py assembles every section into the recipe's PipelineConfig).

Sections are pydantic dataclasses (frozen, strict, no unknown keys, no nan or inf): they keep the
dataclass API the code uses (`dataclasses.replace` validates again, `asdict`, pickling), and a
setting's range or choices is a field constraint, checked the same way wherever a section is made.
"""

from __future__ import annotations

from typing import Any, Literal

import pydantic
import pydantic.dataclasses
from pydantic.fields import FieldInfo

# defer_build: a section's validator is built when it is first used, not when its module is imported, so
# `vtfset --help` builds none of them.
STRICT = pydantic.ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, defer_build=True)


class ConfigError(ValueError):
    """A recipe that cannot be loaded; the message names the file and key at fault."""


def setting(default: Any, help: str, *, min: float | None = None, max: float | None = None,
            above: float | None = None, below: float | None = None, choices: tuple | None = None,
            speed: bool = False, path_unless: tuple | None = None, names: bool = False) -> Any:
    """A config field with its default, a one-line description and the range it must lie in:
    `min` / `max` are bounds the value may equal, `above` / `below` bounds it may not (a rate that
    must be positive, a share below 1). A side with neither is unbounded (nan and inf are refused).

    `speed`: the key changes how fast results are made, never the results (threads, batch sizes),
    so it is left out of fingerprints and changing it reruns nothing.
    `path_unless`: the key is a path, resolved relative to the recipe file that sets it, unless it is
    one of these names (bundled things).
    `names`: the key is a list of names (strings), not of numbers.
    """
    meta = {"help": help, "min": min, "max": max, "above": above, "below": below, "choices": choices, "speed": speed,
            "path_unless": path_unless, "names": names}
    bounds = {"ge": min, "le": max, "gt": above, "lt": below}
    if isinstance(default, (list, dict)):
        return pydantic.Field(default_factory=lambda: type(default)(default), **bounds, description=help,
                              json_schema_extra=meta)
    return pydantic.Field(default, **bounds, description=help, json_schema_extra=meta)


def _field_type(annotation: Any, meta: dict) -> Any:
    """The type pydantic checks: choices become a Literal, a bare `list` a list of names or numbers."""
    is_list = annotation in ("list", list)
    if meta["choices"] is not None:
        one = Literal[tuple(meta["choices"])]
        return list[one] if is_list else one
    if is_list:
        return list[str] if meta["names"] else list[int | float]
    return annotation


def section(cls: type) -> type:
    """Declare a config section: `@section class XConfig:` with `setting` fields."""
    for name, annotation in list(cls.__annotations__.items()):
        info = cls.__dict__.get(name)
        if isinstance(info, FieldInfo) and isinstance(info.json_schema_extra, dict):
            info.json_schema_extra["list"] = annotation in ("list", list)
            cls.__annotations__[name] = _field_type(annotation, info.json_schema_extra)
    return pydantic.dataclasses.dataclass(frozen=True, config=STRICT)(cls)


def field_meta(cls: type) -> dict[str, dict]:
    """Each `setting` field's declaration (help, min, max, above, below, choices, speed, path_unless,
    names, and whether it is a list), by name; a field that is a nested section has none."""
    return {name: info.json_schema_extra for name, info in cls.__pydantic_fields__.items()
            if isinstance(info.json_schema_extra, dict)}
