"""The x86-64 instruction-set level the numeric libraries run at, and how to hold them to a lower one.

Float results differ in their last digits between a library's AVX-512, AVX2 and SSE kernels (wider
vectors sum in another order, fused multiply-adds round once), so the same run gives the same bytes
only on the same kind of CPU. To check what holds across CPUs on one machine, the suite (`make
test-isa`) and one test (tests/test_isa.py) rerun work with the libraries held to the level below
this CPU's best: AVX2 on an AVX-512 machine, SSE4.2 (x86-64-v2) on an AVX2 one.

Held through their own documented switches: torch (ATen's vector kernels, MKL, oneDNN), NumPy's
loops, OpenBLAS (NumPy's and SciPy's) and OpenCV. onnxruntime (the encoder, RetinaFace) and LiteRT's
XNNPACK (Face Mesh) choose their kernels by CPUID and have no such switch: they run at the CPU's best
on both sides, so a forced run differs from a plain one in every stage but those models' own sums.

`python -m vtfset.bench.isa env [LEVEL]` prints the variables as NAME=VALUE words for `env`.
"""

from __future__ import annotations

import os
import sys

from ..encoder.precision import cpu_features

LEVELS = ("x86-64-v2", "avx2", "avx512")  # lowest first
HELD = "VTFSET_ISA"  # set beside the libraries' switches: the level a run was held to, for its figures

# A level's CPU flags (as /proc/cpuinfo names them): the CPU has the level when it has them all.
LEVEL_FLAGS = {
    "x86-64-v2": ("sse4_2", "popcnt", "ssse3"),
    "avx2": ("avx", "avx2", "fma", "f16c", "bmi2"),
    "avx512": ("avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"),
}

# OpenCV's dispatched features above each level, with the CPU flags each needs: OpenCV warns on every
# import when told to disable a feature the CPU lacks, so only those it has are named.
_OPENCV_ABOVE = {
    "avx2": {"AVX_VNNI": ("avx_vnni",), "AVX512F": ("avx512f",), "AVX512-COMMON": ("avx512f", "avx512cd"),
             "AVX512-SKX": LEVEL_FLAGS["avx512"], "AVX512-CLX": LEVEL_FLAGS["avx512"] + ("avx512_vnni",),
             "AVX512-CNL": LEVEL_FLAGS["avx512"] + ("avx512ifma", "avx512vbmi"),
             "AVX512-ICL": LEVEL_FLAGS["avx512"] + ("avx512_vbmi2", "avx512_bitalg", "avx512_vpopcntdq"),
             "AVX512-KNL": ("avx512f", "avx512er", "avx512pf"), "AVX512-KNM": ("avx512f", "avx512_4fmaps")},
}
_OPENCV_ABOVE["x86-64-v2"] = {"AVX": ("avx",), "FP16": ("f16c",), "FMA3": ("fma",), "AVX2": ("avx2",),
                              **_OPENCV_ABOVE["avx2"]}

# NumPy's dispatch targets above each level (NumPy 2.4 names groups X86_V3/X86_V4, earlier releases
# single features): only those this NumPy dispatches to may be disabled, or it refuses to import.
_NUMPY_ABOVE = {"avx2": ("X86_V4", "AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX", "AVX512_CLX",
                         "AVX512_CNL", "AVX512_ICL", "AVX512_SPR")}
_NUMPY_ABOVE["x86-64-v2"] = ("X86_V3", "AVX", "F16C", "FMA3", "AVX2") + _NUMPY_ABOVE["avx2"]

_HOLD = {  # each library's own switch, set to the level
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2",
             "OPENBLAS_CORETYPE": "Haswell"},
    "x86-64-v2": {"ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
                  "ONEDNN_MAX_CPU_ISA": "SSE41", "OPENBLAS_CORETYPE": "Nehalem"},
}


def native_level(flags: set[str] | None = None) -> str | None:
    """The highest level this CPU has (None: not an x86-64 CPU these levels describe)."""
    flags = cpu_features() if flags is None else flags
    have = [level for level in LEVELS if set(LEVEL_FLAGS[level]) <= flags]
    return have[-1] if have and have[0] == LEVELS[0] else None


def level_below(level: str) -> str | None:
    index = LEVELS.index(level)
    return LEVELS[index - 1] if index > 0 else None


def forced_env(level: str, flags: set[str] | None = None) -> dict[str, str]:
    """The variables that hold the libraries to `level` on this CPU ({} for the CPU's own best)."""
    flags = cpu_features() if flags is None else flags
    native = native_level(flags)
    if level not in LEVELS or native is None or LEVELS.index(level) > LEVELS.index(native):
        raise ValueError(f"instruction-set level {level!r}: expected one of this CPU's "
                         f"{LEVELS[:LEVELS.index(native) + 1] if native else '(none)'}")
    if level == native:
        return {}
    from numpy._core._multiarray_umath import __cpu_dispatch__

    numpy = [name for name in _NUMPY_ABOVE[level] if name in __cpu_dispatch__]
    opencv = [name for name, needs in _OPENCV_ABOVE[level].items() if set(needs) <= flags]
    return {HELD: level, **_HOLD[level], **({"NPY_DISABLE_CPU_FEATURES": ",".join(numpy)} if numpy else {}),
            **({"OPENCV_CPU_DISABLE": ",".join(opencv)} if opencv else {})}


def describe(flags: set[str] | None = None) -> str:
    """The CPU's level in words, and the level the libraries were held to if they were, for the
    benches' machine line (figures differ in their last digits between levels)."""
    level = native_level(flags)
    held = os.environ.get(HELD)
    return (level or "instruction-set level unknown") + (f", libraries held to {held}" if held else "")


def main(argv: list[str]) -> int:
    if argv[:1] != ["env"] or len(argv) > 2:
        print("usage: python -m vtfset.bench.isa env [LEVEL]   (LEVEL: the one below this CPU's best by default)",
              file=sys.stderr)
        return 2
    native = native_level()
    level = argv[1] if len(argv) == 2 else (level_below(native) if native else None)
    if level is None:
        print(f"this CPU ({native or 'not x86-64'}) has no lower level to hold the libraries to", file=sys.stderr)
        return 2
    try:
        env = forced_env(level)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    print(" ".join(f"{k}={v}" for k, v in env.items()) or f"{HELD}={level}")
    print(f"holding the numeric libraries to {level} (this CPU: {native})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
