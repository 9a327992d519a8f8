"""What holds across CPUs (docs/architecture.md, "Determinism"): one demo video rerun with the numeric
libraries held to the instruction set below this CPU's best keeps its flags, and its figures to the
stated tolerance, beside the same clip of the shared demo run."""

import json
import os
import subprocess
import sys

import pytest

from vtfset.bench.isa import HELD, forced_env, level_below, native_level
from vtfset.manifest import load_manifest, write_manifest_csv
from vtfset.recipe import Recipe, finished, recipe_path
from vtfset.stages import declared_flags

pytestmark = pytest.mark.slow

# What docs/architecture.md states for a clip rerun on another instruction set: its flags the same,
# and each figure a flag is judged by within this share of that flag's threshold (measured: at most
# 0.084, the encoder's jaw correlation; the demo's clips keep at least 0.15 from every threshold).
FIGURE_SHARE_OF_THRESHOLD = 0.15


def test_the_numeric_libraries_can_be_held_to_each_lower_level():
    avx512 = {"sse4_2", "popcnt", "ssse3", "avx", "avx2", "fma", "f16c", "bmi2",
              "avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl", "avx512_vnni"}
    assert native_level(avx512) == "avx512" and level_below("avx512") == "avx2"
    held = forced_env("avx2", avx512)
    assert held["ATEN_CPU_CAPABILITY"] == "avx2" and held["OPENBLAS_CORETYPE"] == "Haswell"
    # OpenCV is told only of features the CPU has (it warns on every import about the others).
    assert "AVX512-SKX" in held["OPENCV_CPU_DISABLE"] and "AVX512-KNL" not in held["OPENCV_CPU_DISABLE"]
    avx2 = avx512 - {f for f in avx512 if f.startswith("avx512")}
    assert native_level(avx2) == "avx2" and forced_env("avx2", avx2) == {}
    assert forced_env("x86-64-v2", avx2)["OPENCV_CPU_DISABLE"] == "AVX,FP16,FMA3,AVX2"
    with pytest.raises(ValueError, match="avx512"):
        forced_env("avx512", avx2)  # a level the CPU lacks cannot be forced


def test_a_clip_rerun_on_the_lower_instruction_set_keeps_its_flags_and_figures(demo_run, tmp_path):
    # Under `make test-isa` this process is held already: the rerun goes one level lower still.
    running = os.environ.get(HELD) or native_level() or "x86-64-v2"
    level = level_below(running)
    if level is None:
        pytest.skip(f"no instruction-set level below {running} to hold the libraries to")
    row = load_manifest(demo_run.work / "input" / "manifest.csv")[0]
    write_manifest_csv(tmp_path / "one.csv", [row])
    env = {**os.environ, **forced_env(level)}
    done = subprocess.run([sys.executable, "-c", "import sys; from vtfset.entry import main; sys.exit(main())",
                           "run", "--pipeline", str(recipe_path("demo")), "--manifest", str(tmp_path / "one.csv"),
                           "--workdir", str(tmp_path / "held"), "--until", "render"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    held, plain = finished(tmp_path / "held", "render"), finished(demo_run.work, "render")
    assert held and set(held) <= set(plain)
    config = Recipe.named("demo").config
    for clip, record in held.items():
        here, there = record.result, plain[clip].result
        assert here["flags"] == there["flags"] == []
        for _, flag in declared_flags():
            if flag.figure is None:
                continue
            a, b = here["metrics"].get(flag.figure), there["metrics"].get(flag.figure)
            assert (a is None) == (b is None), flag.figure
            if a is not None:
                allowed = FIGURE_SHARE_OF_THRESHOLD * flag.limit(config)
                assert abs(a - b) <= allowed, f"{clip}: {flag.figure} {b} here, {a} held to {level}"
    print(json.dumps({"level": level, "clips": sorted(held)}))
