"""Fingerprints decide what is stale: a result is reused only while the stage's version, the config
keys it reads, its input and its upstream results are all unchanged.

Config keys marked `speed` (threads, batch sizes, workers: they change how fast a result is made,
not the result) are left out, so tuning them reruns nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

from ..manifest import Video
from ..settings import field_meta
from .stage import Item, Stage


def source_identity(video: Video) -> dict:
    """The manifest row plus the file's size and mtime: hashing every video's bytes would cost a full
    read of the corpus per run, and a re-downloaded or edited file changes its mtime."""
    ident = video.to_dict()
    try:
        st = os.stat(video.path)
        ident["size"], ident["mtime_ns"] = st.st_size, st.st_mtime_ns
    except OSError:
        ident["size"] = ident["mtime_ns"] = None
    return ident


def result_config(section) -> dict:
    """The keys of a config section that can change a stage's results."""
    speed = {name for name, meta in field_meta(type(section)).items() if meta["speed"]}
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(section) if f.name not in speed}


def item_fingerprint(stage: Stage, item: Item, config, upstream: dict, prepared: dict) -> str:
    payload = {
        "stage": stage.name,
        "version": stage.version,
        "prepared": prepared,
        "config": {s: result_config(getattr(config, s)) for s in stage.sections},
        "item": item.id,
        "data": item.data,
        "upstream": upstream,
    }
    if item.video is not None:
        payload["source"] = source_identity(item.video)
    blob = json.dumps(payload, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:20]
