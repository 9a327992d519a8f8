"""Checkpoints and run folders. Everything is a torch weights-only file (tensors, numbers, strings,
lists and dicts: `torch.load(weights_only=True)` refuses anything else) or JSON; no pickled
objects, so loading a checkpoint cannot run code.

    RUN/run.json                         the config (and what trained it)
    RUN/checkpoints/<stage>-epoch-NNNN.pt  model + optimiser state after each epoch
    RUN/model.pt                         the final weights (state dict only)
    RUN/train-log.jsonl                  one line per epoch: losses, codebook usage, throughput
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import torch

from vtfset.trainer.config import RUN_FILE, TrainConfig, from_dict
from vtfset.trainer.data import Normaliser
from vtfset.trainer.errors import TrainerError

STAGES = ("vqvae", "transformer")
_CHECKPOINT = re.compile(r"^(vqvae|transformer)-epoch-(\d{4})\.pt$")


def save(path: Path, payload: dict[str, Any]) -> None:
    """Atomically: a temporary name, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".partial")
    with open(temporary, "wb") as f:
        torch.save(payload, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def load(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise TrainerError(f"{path}: checkpoint missing")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a damaged file
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise TrainerError(f"{path}: corrupt or unreadable checkpoint ({reason})") from None


def checkpoint_path(run: Path, stage: str, epoch: int) -> Path:
    return run / "checkpoints" / f"{stage}-epoch-{epoch:04d}.pt"


def latest(run: Path, stage: str) -> tuple[int, Path] | None:
    """The last finished epoch of a stage (1-based count of epochs done) and its file."""
    found = []
    for path in (run / "checkpoints").glob(f"{stage}-epoch-*.pt"):
        match = _CHECKPOINT.match(path.name)
        if match:
            found.append((int(match.group(2)), path))
    return max(found) if found else None


def check_run_config(run: Path, config: TrainConfig) -> bool:
    """Whether run.json exists; an existing one must hold the same config (a run resumes, it does
    not change), else TrainerError. Reads only: asked before the data loads, so a wrong --out is
    refused at once and a refused start writes nothing."""
    path = run / RUN_FILE
    if not path.is_file():
        return False
    try:
        existing = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TrainerError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(existing, dict) or existing.get("config") != json.loads(json.dumps(config.to_dict())):
        raise TrainerError(f"{path}: this run was started with another config; use a new --out folder")
    return True


def write_run_config(run: Path, config: TrainConfig) -> None:
    """run.json, unless it is there already (with the same config: check_run_config)."""
    path = run / RUN_FILE
    wanted = {"config": config.to_dict()}
    if check_run_config(run, config):
        return
    run.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(RUN_FILE + ".partial")
    temporary.write_text(json.dumps(wanted, indent=2, sort_keys=True) + "\n")
    os.replace(temporary, path)


def read_run_config(run: Path) -> TrainConfig:
    path = run / RUN_FILE
    if not path.is_file():
        raise TrainerError(f"{run}: not a trainer run (no run.json); train one with `vtfset train`")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))["config"]
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise TrainerError(f"{path}: not a trainer run file ({e})") from None
    if not isinstance(data, dict):
        raise TrainerError(f"{path}: not a trainer run file (its config is a {type(data).__name__}, not an object)")
    return from_dict({"base": "tiny", **data}, str(path))  # every key is given: the base fills nothing


def load_model(run: Path):
    """The trained Talker of a run folder (RUN/model.pt), in eval mode on the CPU."""
    from vtfset.trainer.model import Talker

    run = Path(run)
    config = read_run_config(run)
    state = _weights(run)
    model = Talker(config)
    try:
        model.load_state_dict(state["model"])
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        reason = str(e).splitlines()[0]
        raise TrainerError(f"{run / 'model.pt'}: weights do not fit the run's config ({reason})") from None
    return model.eval()


def load_normaliser(run: Path) -> Normaliser:
    """The training-set statistics of a run's model (RUN/model.pt, where they are buffers),
    without building the model: what a process that only reads data needs."""
    run = Path(run)
    state = _weights(run)["model"]
    try:
        return Normaliser.from_state_dict(state)
    except (KeyError, AttributeError, TypeError) as e:
        raise TrainerError(f"{run / 'model.pt'}: weights lack the normalisation statistics ({e})") from None


def _weights(run: Path) -> dict[str, Any]:
    state = load(run / "model.pt")
    if not isinstance(state, dict) or not isinstance(state.get("model"), dict):
        raise TrainerError(f"{run / 'model.pt'}: not a trainer weights file (expected a dict with 'model', "
                           f"found {type(state).__name__})")
    return state
