"""Which encoder precision pays on this machine: `encode.precision = "auto"`.

int8 (the pack's quantised encoder, `vtfset models quantize`) is fast only where the CPU has 8-bit
dot-product instructions: on the Xeon with AMX the docs measured, the DECA-sized int8 encoder ran
3.47x fp32; on an AVX2-only AMD EPYC it ran 1.2x, and the stand-in's int8 0.83x (slower). So "auto"
picks int8 when the pack has an int8 encoder and the CPU has VNNI or AMX, and fp32 otherwise.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

INT8_FEATURES = ("amx_int8", "avx512_vnni", "avx_vnni")  # /proc/cpuinfo's names for them
PRECISIONS = ("auto", "fp32", "int8", "fp16")


@lru_cache(maxsize=1)
def cpu_features() -> frozenset[str]:
    """The CPU's feature flags (Linux's /proc/cpuinfo); empty where they cannot be read."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def int8_features() -> list[str]:
    return [f for f in INT8_FEATURES if f in cpu_features()]


def effective(precision: str, has_int8: bool) -> str:
    """The precision the encoder runs at: `precision` itself unless it is "auto"."""
    if precision != "auto":
        return precision
    return "int8" if has_int8 and int8_features() else "fp32"
