"""Heavy libraries loaded on first use, so the commands that never touch them start fast.

`vtfset status`, `qa serve` and `--help` import every stage module (the registry, the config) but
decode no video and run no model: PyAV, OpenCV and onnxruntime cost about 0.5 s of a cold start
between them. A module that needs one writes `av = lazy_module("av")` where it would write
`import av`; the library loads at the first attribute read (the standard library's LazyLoader).
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_module(name: str) -> ModuleType:
    """`name`, imported when an attribute of it is first read (at once if it is imported already)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module
