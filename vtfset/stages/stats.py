"""The stats stage: the finished dataset in one folder, and its statistics.

The dataset folder holds each split's shards (train/train-000000.tar, ...: hard links to the shard
stage's files, so nothing is copied), `index.json` (every shard with samples, bytes and sha256, the
per-split statistics, the QA counts, the dataset fingerprint), and the statistics: the dataset's
row of the paper's Table 1, per-split counts and histograms (stats.json, stats.md, card.md, PNGs).
`vtfset shards validate` checks it; the trainer reads it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

from ..dataset.config import StatsConfig
from ..dataset.shards import INDEX, ShardInfo, write_index
from ..dataset.stats import FILES, PLOTS, write_stats
from ..runner import DIR, Budget, ConfigView, File, Item, ItemError, PerGroup, Result, Stage

VERSION = "2"  # 2: whole clip counts on the histograms' axis
SPLITS = ("train", "val", "test")
OUTPUTS = {
    "index": File(INDEX, "json"),
    "stats": File(FILES["stats"], "json"),
    "table": File(FILES["table"], "text/markdown"),
    "card": File(FILES["card"], "text/markdown"),
    **{f"plot_{field}": File(name, "image/png", required=False) for field, (name, _) in PLOTS.items()},
    **{split: File(split, DIR, required=False) for split in SPLITS},
}


def _link(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:  # a workspace spread over file systems
        shutil.copy2(source, target)


def run(item: Item, inputs: dict[str, dict[str, Result]], config: ConfigView, out: Path, budget: Budget) -> dict:
    # A split whose shards failed (a review that emptied it: the shard stage's split_too_small) is
    # no dataset: one without its train split would validate and then starve the trainer.
    (split,) = inputs["split"].values()
    missing = sorted({s["id"] for s in split.result["splits"]} - set(inputs["shard"]))
    if missing:
        raise ItemError("split_missing", f"split(s) {', '.join(missing)} have no finished shards (the reason: "
                        f"{', '.join(f'W/shard/_failed/{m}.json' for m in missing)}; `vtfset status W`): the "
                        "dataset is not built without them")
    infos, qa = [], {}
    for split, shard in sorted(inputs["shard"].items()):
        for s in shard.result["shards"]:
            _link(shard.path("shards") / s["file"], out / s["path"])
            infos.append(ShardInfo(s["path"], s["split"], s["samples"], s["bytes"], s["sha256"], s["subjects"],
                                   s["seconds"], s["frames"]))
        for key, n in shard.result["qa"].items():
            qa[key] = qa.get(key, 0) + n
    fingerprint = hashlib.sha256("".join(sorted(i.sha256 for i in infos)).encode()).hexdigest()[:20]
    write_index(out, infos, {"qa": qa}, fingerprint)
    stats = write_stats(out, out, config.stats, name=config.stats.dataset_name)
    return {"shards": len(infos), "samples": sum(i.samples for i in infos), "fingerprint": fingerprint,
            "table1": stats["table1"], "qa": qa}


STAGE = Stage(name="stats", version=VERSION, run=run, settings=StatsConfig, after=("shard", "split"),
              items=PerGroup("shard", by="dataset"), outputs=OUTPUTS)
