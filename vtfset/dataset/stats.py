"""`vtfset stats DIR`: the dataset's row of the paper's Table 1, per-split counts, QA figures and
histograms of clip length and head-pose range, read from the shards one sample at a time.

Table 1's yes/no columns are decided from what the shards hold, not from what the pipeline meant
to write:
- mouth movement: at least half of the clips open and close the jaw by `moving_degrees` or more;
- detailed shape: at least half of the clips carry a detail code that changes over time (mean std
  over frames of its 128 values at least `moving_detail`);
- head pose: at least half of the clips turn the head by `moving_degrees` or more (the largest
  rotation away from the clip's mean head orientation);
- in-the-wild: "yes" when no clip comes from generated video (json `synthetic`), "no" when all
  do, "partly" otherwise.
"""

from __future__ import annotations

import json
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np

from vtfset import __version__

from ..heads.layout import GLOBAL_ROTATION
from ..pose import jaw_degrees
from .config import StatsConfig
from .format import decode_npz
from .schema import READABLE_VERSIONS, SAMPLE
from .shards import INDEX, TarMemberError, iter_tar_samples, read_index, shard_file

TABLE1_COLUMNS = ("Dataset", "Subjects", "Sentences", "Hours", "Mouth movement", "Detailed shape", "Head pose",
                  "In-the-wild")
PLOTS = {"clip_seconds": ("clip_length.png", "Clip length (s)"),
         "pose_range_deg": ("head_pose_range.png", "Head rotation away from the clip's mean (degrees)")}


def clip_motion(arrays: dict[str, np.ndarray]) -> dict[str, float]:
    """A clip's motion figures: jaw opening range and head rotation range (degrees), detail std."""
    pose = np.asarray(arrays["pose"], dtype=np.float64)
    if len(pose) == 0:
        return {"jaw_range_deg": 0.0, "pose_range_deg": 0.0, "detail_std": 0.0}
    from scipy.spatial.transform import Rotation  # loaded by the first statistics, not with vtfset

    jaw = jaw_degrees(pose)
    head = Rotation.from_rotvec(pose[:, GLOBAL_ROTATION])
    away = (head.mean().inv() * head).magnitude()
    return {"jaw_range_deg": float(jaw.max() - jaw.min()), "pose_range_deg": float(np.degrees(away.max())),
            "detail_std": float(np.asarray(arrays["detail"], dtype=np.float64).std(axis=0).mean())}


CHECKS = ("sync_lag_ms", "sync_correlation", "encoder_jaw_r", "encoder_yaw_r", "encoder_pitch_r")


def _checks(meta: dict) -> dict:
    """A sample's sync and encoder-agreement figures (None where it has none)."""
    sync, agree = meta.get("sync") or {}, meta.get("agreement") or {}
    lag = sync.get("lag_s")
    return {"sync_lag_ms": None if lag is None else 1000 * lag, "sync_correlation": sync.get("correlation"),
            **{f"encoder_{k}_r": agree.get(k) for k in ("jaw", "yaw", "pitch")}}


def _samples_of(file, name: str):
    """The shard's samples; a shard that is not a readable tar names itself in the error."""
    try:
        yield from iter_tar_samples(file)
    except TarMemberError as e:
        raise ValueError(f"{name}: {e}") from None


def dataset_stats(root: str | Path, config: StatsConfig = StatsConfig(), name: str | None = None) -> dict:
    """Statistics of the dataset at root (json-ready). Streams the shards; keeps a few numbers per clip."""
    root = Path(root)
    index = read_index(root)
    if index.get("format_version") not in READABLE_VERSIONS:
        raise ValueError(f"{root / INDEX}: format_version {index.get('format_version')!r}, expected one of "
                         f"{READABLE_VERSIONS} (`vtfset shards validate {root}` lists every problem)")
    per_clip: list[dict] = []
    splits: dict[str, dict] = {}
    verdicts: Counter = Counter()
    flags: Counter = Counter()
    synthetic = Counter()
    coefficients = Counter()
    packs = Counter()  # the model packs that made the coefficients: "kind name version"
    seen: dict[str, str] = {}  # key -> the shard it was first read in: a clip counts once
    for entry in index.get("shards", []):
        path = shard_file(root, entry)  # ValueError for an entry without a path or one leaving the dataset
        with open(path, "rb") as file:
            for key, members in _samples_of(file, entry["path"]):
                if key in seen:
                    raise ValueError(f"{entry['path']}:{key}: the sample is also in {seen[key]} (a shard listed twice "
                                     f"in {INDEX}?); `vtfset shards validate {root}` lists every problem")
                seen[key] = entry["path"]
                try:
                    meta = json.loads(members["json"])
                    problems = SAMPLE.field_problems(meta)
                    if problems:
                        raise ValueError("; ".join(message for _, message in problems))
                    arrays = decode_npz(members["npz"])
                    if meta["frames"] != len(arrays["pose"]):  # hours come from the count: it must be the arrays'
                        raise ValueError(f"its json says {meta['frames']!r} frames, its arrays hold {len(arrays['pose'])}")
                    seconds = meta["frames"] / meta["fps"]
                    figures = clip_motion(arrays)
                    per_clip.append({"seconds": seconds, **figures, **_checks(meta)})
                    split = splits.setdefault(meta["split"], {"clips": 0, "subjects": set(), "seconds": 0.0,
                                                              "frames": 0})
                    split["clips"] += 1
                    split["subjects"].add(meta["subject"])
                    split["seconds"] += seconds
                    split["frames"] += meta["frames"]
                    qa = meta.get("qa") or {}
                    verdicts[qa.get("verdict", "unreviewed")] += 1
                    flags.update(qa.get("flags") or [])
                    synthetic[bool(meta.get("synthetic", False))] += 1
                    coefficients[meta.get("coefficients")] += 1
                    pack = meta.get("pack") or {}
                    packs[" ".join(str(pack.get(k, "?")) for k in ("kind", "name", "version"))] += 1
                except (KeyError, ValueError, TypeError, OSError, AttributeError, IndexError, EOFError,
                        zipfile.BadZipFile) as e:  # TypeError: also an unhashable subject, split or flag
                    raise ValueError(f"{entry['path']}:{key}: not a valid sample ({type(e).__name__}: {e}); "
                                     f"`vtfset shards validate {root}` lists every problem") from None
    subjects = set().union(*(s["subjects"] for s in splits.values())) if splits else set()
    clips = len(per_clip)
    hours = sum(c["seconds"] for c in per_clip) / 3600

    def most(values: list[float], threshold: float) -> str:
        return "yes" if values and np.mean(np.asarray(values) >= threshold) >= 0.5 else "no"

    in_the_wild = "yes" if not synthetic[True] else ("no" if not synthetic[False] else "partly")
    table1 = {
        "Dataset": name or root.resolve().name,
        "Subjects": len(subjects),
        "Sentences": clips,
        "Hours": round(hours, 2) if hours >= 1 else round(hours, 4),
        "Mouth movement": most([c["jaw_range_deg"] for c in per_clip], config.moving_degrees),
        "Detailed shape": most([c["detail_std"] for c in per_clip], config.moving_detail),
        "Head pose": most([c["pose_range_deg"] for c in per_clip], config.moving_degrees),
        "In-the-wild": in_the_wild,
    }
    histograms = {}
    for field in PLOTS:
        values = np.asarray([c["seconds" if field == "clip_seconds" else field] for c in per_clip], dtype=np.float64)
        if len(values):
            counts, edges = np.histogram(values, bins=config.histogram_bins)
            histograms[field] = {"counts": counts.tolist(), "edges": [round(e, 6) for e in edges.tolist()],
                                 "min": float(values.min()), "median": float(np.median(values)),
                                 "max": float(values.max())}
    return {
        "name": table1["Dataset"],
        "vtfset_version": __version__,
        "fingerprint": index.get("fingerprint", ""),
        "table1": table1,
        "splits": {s: {"subjects": len(v["subjects"]), "clips": v["clips"], "hours": round(v["seconds"] / 3600, 4),
                       "frames": v["frames"]} for s, v in sorted(splits.items(), key=lambda kv: _split_rank(kv[0]))},
        "qa": {"verdicts": dict(sorted(verdicts.items())), "flags": dict(sorted(flags.items()))},
        "coefficients": {str(k): v for k, v in sorted(coefficients.items(), key=lambda kv: str(kv[0]))},
        "packs": dict(sorted(packs.items())),
        # The mesh stage's sync and the encoder's agreement with it, over the clips that carry them
        # (docs/media.md): a mismatched encoder shows here on the first clips.
        "checks": {f"{name}_median": _median([c for c in per_clip if c.get(name) is not None], name)
                   for name in CHECKS},
        "motion": {"jaw_range_deg_median": _median(per_clip, "jaw_range_deg"),
                   "pose_range_deg_median": _median(per_clip, "pose_range_deg"),
                   "detail_std_median": _median(per_clip, "detail_std")},
        "histograms": histograms,
    }


def _split_rank(split: str) -> tuple[int, str]:
    order = ("train", "val", "test")
    return (order.index(split) if split in order else len(order), split)


def _median(rows: list[dict], field: str) -> float | None:
    return float(np.median([r[field] for r in rows])) if rows else None


def write_plots(stats: dict, out: str | Path) -> list[Path]:
    """The histograms as PNG files in out (matplotlib's Agg backend: no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for field, (filename, label) in PLOTS.items():
        histogram = stats["histograms"].get(field)
        if histogram is None:
            continue
        figure = Figure(figsize=(5, 3), dpi=100)
        axes = figure.subplots()
        edges = np.asarray(histogram["edges"])
        axes.bar(edges[:-1], histogram["counts"], width=np.diff(edges), align="edge", edgecolor="black")
        axes.set_xlabel(label)
        axes.set_ylabel("clips")
        axes.yaxis.set_major_locator(MaxNLocator(integer=True))  # clips come whole
        axes.set_title(f"{stats['name']}: {sum(histogram['counts'])} clips")
        figure.tight_layout()
        path = out / filename
        figure.savefig(path, metadata={"Software": None})
        written.append(path)
    return written


def to_markdown(stats: dict) -> str:
    """Table 1's row, the per-split counts and the QA figures as markdown."""
    t = stats["table1"]
    lines = ["| " + " | ".join(TABLE1_COLUMNS) + " |", "|" + "---|" * len(TABLE1_COLUMNS),
             "| " + " | ".join(str(t[c]) for c in TABLE1_COLUMNS) + " |", "",
             "| split | subjects | clips | hours | frames |", "|---|---|---|---|---|"]
    for split, s in stats["splits"].items():
        lines.append(f"| {split} | {s['subjects']} | {s['clips']} | {s['hours']:.4f} | {s['frames']} |")
    verdicts = ", ".join(f"{k} {v}" for k, v in stats["qa"]["verdicts"].items()) or "none"
    flags = ", ".join(f"{k} {v}" for k, v in stats["qa"]["flags"].items()) or "none"
    lines += ["", f"QA verdicts: {verdicts}. QA flags: {flags}.", made_by(stats)]
    checks = {k: v for k, v in (stats.get("checks") or {}).items() if v is not None}
    if checks:
        lines.append("Sync and encoder agreement (medians over clips): "
                     + ", ".join(f"{k.removesuffix('_median')} {v:.3g}" for k, v in checks.items()) + ".")
    for field, (filename, label) in PLOTS.items():
        h = stats["histograms"].get(field)
        if h:
            lines.append(f"{label}: min {h['min']:.2f}, median {h['median']:.2f}, max {h['max']:.2f} "
                         f"(histogram: {filename}).")
    return "\n".join(lines) + "\n"


def made_by(stats: dict) -> str:
    """Which packs made the coefficients, in words: a stand-in pack's are the stand-in head's, not
    FLAME's, however FLAME-like their layout (docs/models.md)."""
    packs = stats.get("packs") or {}
    if not packs:
        return "Coefficients from: no pack recorded."
    text = "Coefficients from: " + ", ".join(f"{p} ({n} clips)" for p, n in packs.items()) + "."
    from vtfset.packs.registry import KINDS

    kinds = {p.split(" ")[0] for p in packs}
    if any(not KINDS[kind].flame_coefficients for kind in kinds if kind in KINDS):
        text += (" A stand-in pack's coefficients are vtfset's stand-in head's parameters (its own identity, "
                 "expression and detail models), not FLAME's: they drive that head, and its detailed shape "
                 "comes from an untrained detail decoder.")
    return text


def dataset_card(stats: dict, description: str = "", license: str = "", source: str = "") -> str:
    """The dataset card of docs/data-format.md, filled in from the statistics."""
    t = stats["table1"]
    coefficient_kinds = ", ".join(stats["coefficients"]) or "none"
    split_lines = "\n".join(f"- {s}: {v['subjects']} subjects, {v['clips']} clips, {v['hours']:.4f} h"
                            for s, v in stats["splits"].items())
    return f"""# Dataset card: {stats['name']}

## Summary
{description or '(what the dataset is and what it is for)'}

| | |
|---|---|
| Subjects | {t['Subjects']} |
| Sentences (clips) | {t['Sentences']} |
| Hours | {t['Hours']} |
| Mouth movement | {t['Mouth movement']} |
| Detailed shape | {t['Detailed shape']} |
| Head pose | {t['Head pose']} |
| In-the-wild | {t['In-the-wild']} |
| Coefficients | {coefficient_kinds} |
| Format | vtfset WebDataset shards, docs/data-format.md (format version in index.json) |
| Built with | vtfset {stats['vtfset_version']}, dataset fingerprint `{stats['fingerprint']}` |

## Splits (subject-disjoint)
{split_lines}

## Source videos and licence
{source or '(where the videos come from, how they were selected)'}

Licence: {license or '(the licence of the videos and of the derived coefficients)'}

## Processing
Faces cropped to 512x512 at 30 fps, audio 16 kHz mono; per-frame coefficients in FLAME's parameter
layout from the model pack named in each sample's json (`pack`), smoothed as recorded in
`fingerprints`. {made_by(stats)} QA
verdicts: {', '.join(f"{k} {v}" for k, v in stats['qa']['verdicts'].items()) or 'none'}; flags:
{', '.join(f"{k} {v}" for k, v in stats['qa']['flags'].items()) or 'none'}.

## Known limitations
(encoder accuracy on this material, subjects or conditions under-represented, known faults)

## Ethics and consent
(consent of the people shown, intended uses, uses to avoid)
"""


FILES = {"stats": "stats.json", "table": "stats.md", "card": "card.md"}  # what write_stats writes, by role


def write_stats(root: str | Path, out: str | Path | None = None, config: StatsConfig = StatsConfig(),
                name: str | None = None) -> dict:
    """FILES and the PNG histograms into out (default: root); returns the stats."""
    from vtfset.atomic import atomic_write_bytes

    out = Path(out) if out is not None else Path(root)
    stats = dataset_stats(root, config, name)
    write_plots(stats, out)
    atomic_write_bytes(out / FILES["stats"], (json.dumps(stats, indent=2, sort_keys=True) + "\n").encode())
    atomic_write_bytes(out / FILES["table"], to_markdown(stats).encode())
    atomic_write_bytes(out / FILES["card"], dataset_card(stats).encode())
    return stats
