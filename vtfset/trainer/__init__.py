"""The VividTalker trainer: two motion VQ-VAEs and the window transformer, trained on vtfset shards.

    from vtfset.trainer import load_config, train, evaluate, animate
    train("shards/", load_config("tiny"), "runs/tiny")
    print(format_report(evaluate("runs/tiny", "shards/", split="test")))
    animate("runs/tiny", "speech.mp3", "speech.mp4")

See docs/trainer.md.
"""

from importlib import import_module

# Each public name loads its module on first use (PEP 562): `vtfset.trainer.errors` (the CLI's
# error type) must not load torch.
_EXPORTS = {"AnimateConfig": "animation", "animate": "animation", "read_audio": "animation", "load_model": "checkpoint",
            "PRESETS": "config", "TrainConfig": "config", "load_config": "config", "preset": "config",
            "TrainerError": "errors", "evaluate": "eval", "format_report": "eval", "train": "training"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"vtfset.trainer.{_EXPORTS[name]}"), name)
