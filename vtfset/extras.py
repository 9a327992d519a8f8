"""Which install extra brings which library, and the one line a command prints when it lacks one.

pyproject.toml says why each dependency sits where it does (docs/install.md). A command that needs
an extra says so with `set_defaults(extra=NAME)` on its parser; when it meets a library that is not
installed, the command line prints

    error: `vtfset train` needs torch, which is not installed: pip install 'vtfset[train]'

and exits 2, instead of a ModuleNotFoundError's traceback.
"""

from __future__ import annotations

# Libraries the extras bring (top-level module name -> extra). A command's own extra wins (torch is
# both the trainer's and the model builders').
EXTRA_OF = {"torch": "train", "tomli_w": "tools", "fast_simplification": "tools", "ray": "ray",
            "pytest": "dev", "playwright": "dev", "hypothesis": "dev"}
# The base install's libraries (module -> distribution): one of these missing is a broken install.
BASE = {"numpy": "numpy", "pydantic": "pydantic", "scipy": "scipy", "av": "av", "cv2": "opencv-contrib-python-headless",
        "onnxruntime": "onnxruntime", "onnx": "onnx", "ai_edge_litert": "ai-edge-litert", "torch": "torch",
        "OpenImageIO": "OpenImageIO", "pyrender": "pyrender", "skimage": "scikit-image", "rich": "rich",
        "soxr": "soxr", "matplotlib": "matplotlib", "threadpoolctl": "threadpoolctl", "webdataset": "webdataset"}


def install(extra: str) -> str:
    return f"pip install 'vtfset[{extra}]'"


def missing_line(error: ModuleNotFoundError, command: str, extra: str | None = None) -> str | None:
    """The one line for `error` met by `vtfset COMMAND` (whose parser declared `extra`, if any);
    None when the missing module is none of vtfset's dependencies (a bug to show in full)."""
    module = (error.name or "").partition(".")[0]
    if module in EXTRA_OF or (extra and module in BASE):
        return f"`vtfset {command}` needs {module}, which is not installed: {install(extra or EXTRA_OF[module])}"
    if module in BASE:
        return (f"`vtfset {command}` needs {module} ({BASE[module]}), part of vtfset's base install, which is "
                f"missing here: pip install vtfset again (or pip install {BASE[module]})")
    return None
