"""The VividTalker trainer: two motion VQ-VAEs and the window transformer, trained on vtfset shards.

    from vtfset.trainer import load_config, train, evaluate, animate
    train("shards/", load_config("tiny"), "runs/tiny")
    print(format_report(evaluate("runs/tiny", "shards/", split="test")))
    animate("runs/tiny", "speech.mp3", "speech.mp4")

See docs/trainer.md.
"""

from vtfset.trainer.animate import AnimateConfig, animate, read_audio
from vtfset.trainer.checkpoint import load_model
from vtfset.trainer.config import PRESETS, TrainConfig, load_config, preset
from vtfset.trainer.errors import TrainerError
from vtfset.trainer.eval import evaluate, format_report
from vtfset.trainer.train import train

__all__ = ["AnimateConfig", "PRESETS", "TrainConfig", "TrainerError", "animate", "evaluate", "format_report",
           "load_config", "load_model", "preset", "read_audio", "train"]
