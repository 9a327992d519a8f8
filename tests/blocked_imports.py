"""Run the `vtfset` command line with some libraries kept out, as a light install would have them:

    python tests/blocked_imports.py REPORT.json ABSENT UNLOADED -- ARGS...

ABSENT and UNLOADED are comma-separated top-level module names ("" for none).
- ABSENT: as if not installed: an import of one raises ModuleNotFoundError (with its `name`), as in
  an install without the extra that brings it (torch without `vtfset[train]`, ray without `[ray]`).
- UNLOADED: installed, but this command must not load it: finding it works (so `vtfset.lazy`'s
  lazy modules are made as usual), and executing it raises ImportError.
Every refused import, absent or unloaded, is written to REPORT.json at exit (even one the code
caught), so a test sees an attempt that a `try: import ... except ImportError` would have hidden.
"""

import atexit
import importlib.abc
import importlib.machinery
import json
import sys

report, absent, unloaded = sys.argv[1], set(filter(None, sys.argv[2].split(","))), set(filter(None, sys.argv[3].split(",")))
assert sys.argv[4] == "--", sys.argv
refused: list[str] = []
atexit.register(lambda: open(report, "w").write(json.dumps(sorted(set(refused)))))


class Refused(importlib.abc.Loader):
    def create_module(self, spec):
        return None

    def exec_module(self, module):
        refused.append(module.__name__)
        raise ImportError(f"{module.__name__} must not be loaded by this command (tests/blocked_imports.py)",
                          name=module.__name__)


class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.partition(".")[0]
        if top in absent:
            refused.append(name)
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        if top in unloaded:
            return importlib.machinery.ModuleSpec(name, Refused(), is_package=True)
        return None


sys.meta_path.insert(0, Blocker())
sys.argv = ["vtfset", *sys.argv[5:]]
from vtfset.entry import main  # noqa: E402 - after the blocker

sys.exit(main())
