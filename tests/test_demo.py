"""`vtfset demo`, the README's first command, end to end: corpus, every stage, the trainer, its
evaluation and an animation, in a fresh folder."""

import re

import av
import pytest

from vtfset.cli import main

pytestmark = pytest.mark.slow


def test_the_demo_runs_every_step_and_says_where_everything_is(tmp_path, capsys):
    work = tmp_path / "vtfset-demo"
    assert main(["demo", "--workdir", str(work)]) == 0
    out = capsys.readouterr().out
    assert "QA flags: none" in out and "| train |" in out
    assert "training the tiny VividTalker model" in out and "lve_mm" in out
    animated = sorted((work / "train").glob("animate-*.mp4"))
    assert len(animated) == 1 and "jaw opening" in out
    # The animation visibly opens and closes the mouth (8 + 8 epochs moved the jaw by 0.8 degrees).
    low, high = map(float, re.search(r"jaw opening (-?[\d.]+)-(-?[\d.]+) degrees", out).groups())
    assert high - low >= 3.0, out
    with av.open(str(animated[0])) as video:
        assert video.streams.video and video.streams.audio
    assert main(["shards", "validate", str(work)]) == 0
    assert main(["demo", "--workdir", str(tmp_path)]) == 2  # a folder that is not its own is refused
