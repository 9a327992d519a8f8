"""How a config key is declared: its default, one line of help and the values it may take.

A leaf module, so that a stage can declare its own section (a frozen dataclass of `setting`
fields) beside its code without importing the recipe machinery in vtfset/config.py, which
assembles every section into the recipe's PipelineConfig.
"""

from __future__ import annotations

from dataclasses import field
from typing import Any


class ConfigError(ValueError):
    """A recipe that cannot be loaded; the message names the file and key at fault."""


def setting(default: Any, help: str, *, min: float | None = None, max: float | None = None,
            choices: tuple | None = None, speed: bool = False, path_unless: tuple | None = None,
            names: bool = False) -> Any:
    """A config field with its default, a one-line description and the range it must lie in.

    `speed`: the key changes how fast results are made, never the results (threads, batch sizes),
    so it is left out of fingerprints and changing it reruns nothing.
    `path_unless`: the key is a path, resolved relative to the recipe file that sets it, unless it is
    one of these names (bundled things).
    `names`: the key is a list of names (strings), not of numbers.
    """
    meta = {"help": help, "min": min, "max": max, "choices": choices, "speed": speed, "path_unless": path_unless,
            "names": names}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)
