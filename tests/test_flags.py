"""Each QA flag declared once, on the stage that raises it (vtfset.qa.flag.Flag in Stage.flags):
`vtfset qa flags` and docs/qa-guide.md's table come from the declarations, and the runner fails an
item that raises a flag nobody declared."""

import importlib
import json
import pkgutil
import re
from pathlib import Path

from vtfset import stages as stage_package
from vtfset.cli import main
from vtfset.recipe import PipelineConfig
from vtfset.qa.flag import Flag, flags_table
from vtfset.runner import Result, Stage
from vtfset.runner.stage import flag_problem
from vtfset.stages import RECIPE, declared_flags

GUIDE = Path(__file__).resolve().parent.parent / "docs" / "qa-guide.md"


def test_qa_flags_lists_every_flag_with_its_stage_threshold_direction_and_meaning(capsys):
    assert main(["qa", "flags", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"] for r in rows} >= {"blurred_face", "no_av_sync", "av_offset", "fit_residual_high", "jitter",
                                         "identity_far", "encoder_pose_disagrees", "fit_diverged"}
    for r in rows:
        assert r["stage"] in {s.name for s in RECIPE} and r["meaning"]
        # A threshold key is a real key of the recipe, read from it (the demo's sync thresholds differ).
        assert (r["threshold"] is None) == (r["value"] is None), r
    assert main(["qa", "flags", "--pipeline", "demo"]) == 0
    assert "`sync.min_correlation` = 0.45" in capsys.readouterr().out
    assert main(["qa", "flags", "--pipeline", "no-such-recipe"]) == 2


def test_the_qa_guides_table_is_the_declarations():
    table = flags_table([flag.row(stage, PipelineConfig()) for stage, flag in declared_flags()])
    assert table in GUIDE.read_text(), ("docs/qa-guide.md's flag table is out of date: paste `vtfset qa flags` "
                                        "into it")


def test_every_flag_a_stage_module_defines_is_one_its_stage_declares():
    declared = {id(flag) for _, flag in declared_flags()}
    defined = []
    for module in pkgutil.iter_modules(stage_package.__path__):
        loaded = importlib.import_module(f"vtfset.stages.{module.name}")
        for name, value in vars(loaded).items():
            for flag in (value if isinstance(value, tuple) else (value,)):
                if isinstance(flag, Flag):
                    defined.append((module.name, name, flag))
    assert defined and all(id(flag) in declared for _, _, flag in defined), \
        [f"{m}.{n}" for m, n, f in defined if id(f) not in declared]
    # No flag name is written as a bare string in a stage's code: each comes from its declaration.
    bare = re.compile(r"""^[A-Z_]*FLAG[A-Z_]*\s*(,\s*[A-Z_]+\s*)*=\s*['"]""")
    for path in Path(stage_package.__path__[0]).glob("*.py"):
        assert not [line for line in path.read_text().splitlines() if bare.match(line)], path


def test_an_item_that_raises_an_undeclared_flag_breaks_its_contract():
    own = Flag("too_dark", "brightness", "crop.max_blur", "below", "the face is too dark")
    stage = Stage(name="toy", version="1", run=lambda *a: {}, flags=(own,))
    assert flag_problem(stage, {"flags": ["too_dark"]}, {}) == ""
    problem = flag_problem(stage, {"flags": ["too_dark", "too_bright"]}, {})
    assert "'too_bright'" in problem and "Stage.flags" in problem
    # A flag an upstream result carries (a per-video stage keeps its clips' flags in their entries)
    # may be passed on, as the render stage passes on every earlier stage's.
    upstream = Result(Path("."), {"clips": [{"id": "c0", "flags": ["second_face"]}]})
    assert flag_problem(stage, {"flags": ["second_face", "too_dark"]}, {"track": upstream}) == ""


def test_calibrate_warns_on_few_clips_and_refuses_a_threshold_that_flags_most_of_them():
    """On 3 clips a 5th percentile of 0.9996-0.9998 rounds to 1.0, which would flag every clip: it is
    left out with its reason, and the fragment says the sample is too small (issue 43)."""
    from vtfset.qa.calibrate import MIN_CLIPS, calibrate, fragment

    figure = next(f for _, f in declared_flags() if f.name == "detection_score")
    records = {f"c{i}": {"metrics": {figure.figure: value}, "flags": []}
               for i, value in enumerate((0.9996, 0.9997, 0.9998))}
    report = calibrate(records, PipelineConfig(), [figure])
    assert figure.threshold not in report["suggested"] and "would flag 100%" in report["refused"][figure.threshold]
    text = fragment(report, "W")
    assert "only 3 clips" in text and f"at least {MIN_CLIPS}" in text and "# not suggested:" in text
    many = {f"c{i}": {"metrics": {figure.figure: 0.9 + i / 1000}, "flags": []} for i in range(MIN_CLIPS)}
    assert calibrate(many, PipelineConfig(), [figure])["warning"] is None
