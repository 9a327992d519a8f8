"""What a shard sample holds, declared once: its tar members, the arrays of its npz, the fields of
its json and the format's version (docs/data-format.md, sections 4 and 5).

The writer (`format.build_sample`, `shards.ShardWriter`), `vtfset shards validate`, the readers,
the statistics and the trainer take from `SAMPLE` what they need, so a new member is one line here
plus the code that produces it (docs/data-format.md, section 4.4).

    SAMPLE.member("audio").extensions        ("flac", "wav")
    SAMPLE.array("pose").shape_of(90)        (90, 6)
    SAMPLE.field_problems({"fps": 0, ...})   [("fps", "fps 0, expected a positive number"), ...]
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass

from vtfset.encoder.contract import OUTPUTS

FORMAT_NAME = "vtfset-webdataset"
# 2: samples may carry arrays their stages declare (listed in the json's "arrays"), "motion" says
# whether the coefficients were fitted to the face mesh or are the encoder's.
# 3: every key is its clip's id, `<video_id>-NNN` (truth shards used `<video_id>-c00` before).
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, FORMAT_VERSION)  # 2 only adds optional, declared members; 3 fixes the key

SAMPLE_RATE = 16000
FRAMES = "T"  # an array's frame axis: as long as the json's `frames`
# Letters, digits, '_' and '-': WebDataset splits a member's name at its first dot, so a key has none.
KEY_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
MAX_KEY_LENGTH = 200

# The contract's per-frame coefficient arrays and their widths, in the contract's order.
COEFFICIENTS: dict[str, int] = dict(OUTPUTS)
RAW_PREFIX = "raw_"
COEFFICIENT_KINDS = ("smoothed", "truth")
# The json field listing the arrays a stage ships beyond the spec's:
# {name: {"dtype": ..., "shape": [dims after the frame axis], "stage": ...}}.
DECLARED = "arrays"
DECLARED_DTYPES = ("float32", "float64", "int32", "uint8", "bool")


@dataclass(frozen=True)
class Member:
    """A tar member `<key>.<extension>`: exactly one of `extensions` (at most one when not required).
    The readers yield it under `name`."""
    name: str
    extensions: tuple[str, ...]
    required: bool = True


@dataclass(frozen=True)
class Array:
    """An array of the npz member; `shape` names the frame axis FRAMES."""
    name: str
    shape: tuple[int | str, ...]
    dtype: str = "float32"
    optional_for: tuple[str, ...] = ()  # the json `coefficients` kinds whose samples may lack it

    def required(self, coefficients: object) -> bool:
        return coefficients not in self.optional_for

    def shape_of(self, frames: int) -> tuple[int, ...]:
        return tuple(frames if d == FRAMES else d for d in self.shape)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# What a json field may hold, by the words a problem gives it.
KINDS = {
    "text": lambda v: isinstance(v, str) and v != "",
    "text or null": lambda v: v is None or isinstance(v, str),
    "a number": _number,
    "a positive number": lambda v: _number(v) and v > 0,
    "a whole number >= 0": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
    "true or false": lambda v: isinstance(v, bool),
    "an object": lambda v: isinstance(v, dict),
    "a list": lambda v: isinstance(v, list),
}


@dataclass(frozen=True)
class Field:
    """A json field; a dotted name is a field of an object field ("qa.verdict")."""
    name: str
    kind: str  # one of KINDS
    required: bool = True
    choices: tuple = ()  # when given, the only values allowed


@dataclass(frozen=True)
class SampleSpec:
    members: tuple[Member, ...]
    arrays: tuple[Array, ...]
    fields: tuple[Field, ...]

    @property
    def extensions(self) -> tuple[str, ...]:
        return tuple(ext for member in self.members for ext in member.extensions)

    def member(self, name: str) -> Member:
        return next(m for m in self.members if m.name == name)

    def array(self, name: str) -> Array:
        return next(a for a in self.arrays if a.name == name)

    def member_problems(self, extensions) -> list[str]:
        """What a sample with members of these extensions lacks, or holds two of."""
        problems = []
        for member in self.members:
            present = [ext for ext in member.extensions if ext in extensions]
            if len(present) > 1 or (member.required and not present):
                problems.append(f"no .{member.extensions[0]} member" if len(member.extensions) == 1 else
                                f"{member.name} members {present}, expected exactly one of {member.extensions}")
        return problems

    def declared(self, name: str, entry: object) -> Array:
        """The array a json's `arrays` entry declares; ValueError when it names an array of the
        spec, or has a bad name, dtype or shape."""
        shape = entry.get("shape") if isinstance(entry, dict) else None
        if (any(a.name == name for a in self.arrays) or not KEY_PATTERN.match(name) or not isinstance(shape, list)
                or not all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in shape)
                or entry.get("dtype") not in DECLARED_DTYPES):
            raise ValueError(f"json {DECLARED}.{name}: expected a new name, a dtype of {DECLARED_DTYPES} and a "
                             "shape list of positive integers")
        return Array(name, (FRAMES, *shape), entry["dtype"])

    def field_problems(self, meta: Mapping) -> list[tuple[str, str]]:
        """(field, message) for each field of the json that is missing or wrong."""
        problems = []
        for field in self.fields:
            *parents, last = field.name.split(".")
            holder = meta
            for parent in parents:
                holder = holder.get(parent)
                if not isinstance(holder, dict):  # the parent's own problem says so
                    break
            else:
                if last not in holder:
                    if field.required:
                        problems.append((field.name, f"json lacks {field.name}"))
                    continue
                value = holder[last]
                if not KINDS[field.kind](value):
                    problems.append((field.name, f"{field.name} {value!r}, expected {field.kind}"))
                elif field.choices and value not in field.choices:
                    problems.append((field.name, f"{field.name} {value!r}, expected one of {field.choices}"))
        return problems


SAMPLE = SampleSpec(
    members=(
        Member("json", ("json",)),
        Member("audio", ("flac", "wav")),  # 16 kHz mono, 16-bit
        Member("mp4", ("mp4",), required=False),  # the 512 crops
        Member("npz", ("npz",)),
    ),
    arrays=(
        *(Array(name, (FRAMES, width)) for name, width in COEFFICIENTS.items()),
        # The encoder's own values, before smoothing; a truth sample has none.
        *(Array(RAW_PREFIX + name, (FRAMES, width), optional_for=("truth",)) for name, width in COEFFICIENTS.items()),
        Array("identity_shape", (COEFFICIENTS["shape"],)),
        Array("identity_tex", (COEFFICIENTS["tex"],)),
        Array("crop_transform", (FRAMES, 3, 3)),
        Array("landmarks", (FRAMES, 5, 2)),
        Array("time", (FRAMES,), "float64"),  # i / fps, written by the builder
    ),
    fields=(
        Field("key", "text"),
        Field("video_id", "text"),
        Field("clip_id", "text"),
        Field("subject", "text"),
        Field("split", "text"),
        Field("fps", "a positive number"),
        Field("sample_rate", "a whole number >= 0", choices=(SAMPLE_RATE,)),
        Field("frames", "a whole number >= 0"),
        Field("audio_samples", "a whole number >= 0"),
        Field("start_s", "a number"),
        Field("end_s", "a number"),
        Field("source", "text"),
        Field("vtfset_version", "text"),
        Field("pack", "an object"),
        Field("fingerprints", "an object"),
        Field("qa", "an object"),
        # A clip rejected in QA never enters a shard.
        Field("qa.verdict", "text", choices=("accepted", "unreviewed")),
        Field("qa.flags", "a list", required=False),
        Field("coefficients", "text", choices=COEFFICIENT_KINDS),
        Field("motion", "text", required=False, choices=("fit", "encoder")),
        Field(DECLARED, "an object", required=False),
        Field("synthetic", "true or false", required=False),
        Field("license", "text or null", required=False),
        Field("source_url", "text or null", required=False),
        Field("sync", "an object", required=False),
        Field("agreement", "an object", required=False),
    ),
)
