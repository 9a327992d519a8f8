"""`vtfset demo`: the whole recipe on a generated corpus, then the trainer briefly on its shards, an
evaluation and one animated test utterance; every step is a command a user can also run alone."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..pose import jaw_degrees
from ..recipe import recipe_path, workspace_view
from ..workspace import Workspace
from .common import CliError, check_workers, say
from .run import announce_dataset, execute


def add_commands(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="run every built stage on generated demo input")
    d.add_argument("--workdir", default="vtfset-demo")
    d.add_argument("--workers", type=int, default=None)
    d.set_defaults(fn=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from ..synth.corpus import CorpusConfig, write_corpus

    workdir = Path(args.workdir)
    check_workers(args.workers)
    Workspace(workdir).check_claimable()  # before the demo's input is written into it
    manifest = workdir / "input" / "manifest.csv"
    if manifest.is_file():
        say(f"demo input: reusing {manifest.parent}")
    else:
        say(f"demo input: writing a synthetic corpus (stand-in heads talking) to {manifest.parent}")
        write_corpus(manifest.parent, CorpusConfig(subjects=3, utterances=2, seconds=(2.5, 3.5), size=DEMO_SIZE),
                     progress=lambda vid, seconds: say(f"  {vid}: {seconds:.1f} s"))
    execute(recipe_path("demo"), manifest, workdir, args.workers, None, claim=False)
    dataset = announce_dataset(workdir)
    if dataset is None:
        raise CliError(f"{workdir}: the demo's pipeline did not finish its dataset; see vtfset status {workdir}")
    _demo_trainer(workdir, dataset)
    say(f"demo done. outputs: {workdir.resolve()}   status: vtfset status {workdir} --json")
    return 0


# 480p: faces of 165-185 px, well above QA's 96 px (at 640x360 they were 125-147, within 1.4x of it).
DEMO_SIZE = (854, 480)
# Enough that the animation opens and closes the mouth (jaw 0.7-6.7 degrees against the clip's own
# 0.3-8.7; 8 + 8 epochs kept it at 1.8-2.6) in about 16 s on 2 cores; docs/trainer.md measures more.
DEMO_TRAIN_EPOCHS = 80
DEMO_CHECKPOINT_EVERY = 20  # the tiny model's epoch is quicker than its checkpoint


def _demo_trainer(workdir: Path, dataset: Path) -> None:
    """Train the tiny model briefly on the demo's shards, evaluate it, animate one test utterance."""
    import dataclasses

    from ..trainer import animate, evaluate, format_report, load_config, train

    tiny = load_config("tiny")
    config = dataclasses.replace(
        tiny, vqvae_optim=dataclasses.replace(tiny.vqvae_optim, epochs=DEMO_TRAIN_EPOCHS,
                                              checkpoint_every=DEMO_CHECKPOINT_EVERY),
        transformer_optim=dataclasses.replace(tiny.transformer_optim, epochs=DEMO_TRAIN_EPOCHS,
                                              checkpoint_every=DEMO_CHECKPOINT_EVERY))
    run = workdir / "train" / "tiny"
    say(f"training the tiny VividTalker model for {DEMO_TRAIN_EPOCHS} + {DEMO_TRAIN_EPOCHS} epochs on {dataset}")
    lines: list[str] = []
    train(dataset, config, run, log=lines.append)
    say(f"  {lines[-1] if lines else ''}\n  run: {run}")
    say(format_report(evaluate(run, dataset, split="test")))
    workspace = workspace_view(workdir)
    (split,) = workspace.finished("split").values()
    test_clip = next(s["members"][0] for s in split.result["splits"] if s["id"] == "test" and s["members"])
    audio = workspace.finished("crop")[test_clip].path("audio")
    video, motion = animate(run, audio, workdir / "train" / f"animate-{test_clip}.mp4")
    with np.load(motion) as z:
        jaw = jaw_degrees(z["pose"])
    with np.load(workspace.finished("smooth")[test_clip].path("coefficients")) as z:
        own = jaw_degrees(z["pose"])
    say(f"animated the test utterance {test_clip}: {video} (jaw opening {jaw.min():.1f}-{jaw.max():.1f} degrees; "
        f"the clip's own motion: {own.min():.1f}-{own.max():.1f})")
