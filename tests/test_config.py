"""Recipes load into typed configs; every bad key is refused with file, key, value and expectation,
and a refused run writes nothing."""

from pathlib import Path

import pytest

from vtfset.cli import main
from vtfset.config import ConfigError
from vtfset.recipe import load_config, recipe_path

ROOT = Path(__file__).parents[1]


def test_shipped_recipes_load():
    paper = load_config(ROOT / "pipelines" / "vtfset.toml")
    assert (paper.media.fps, paper.media.sample_rate, paper.media.crop_size) == (30.0, 16000, 512)
    assert paper.smooth.offsets == [-3, -2, -1, 0]
    assert paper.encode.pack == str(ROOT / "pipelines" / "deca")  # relative to the recipe, not the cwd
    demo = load_config(recipe_path("demo"))
    assert demo.name == "demo" and demo.encode.pack == "standin"


@pytest.mark.parametrize("body, expected", [
    ("[probe]\nscan_pakets = true\n", ["probe.scan_pakets", "unknown key", "scan_packets"]),
    ("[media]\nfps = \"thirty\"\n", ["media.fps", "'thirty'", "expected float"]),
    ("[media]\nsample_rate = 100\n", ["media.sample_rate", "100", "[8000, 96000]"]),
    ("[runner]\nworkers = -1\n", ["runner.workers", "-1", "[0, 1024]"]),
    ("[probe]\nscan_packets = 1\n", ["probe.scan_packets", "expected bool"]),
    ("[smooth]\nweights = [1.0, 2.0]\n", ["smooth.weights", "2 weights for 4 offsets"]),
    ("[medai]\nfps = 30\n", ["medai", "unknown key"]),
    ("media = 3\n", ["media", "expected a table"]),
    ("[media\nfps = 30\n", ["not valid TOML"]),
])
def test_bad_recipe_is_refused_with_file_key_value(tmp_path, body, expected, capsys):
    recipe = tmp_path / "bad.toml"
    recipe.write_text(body)
    with pytest.raises(ConfigError) as err:
        load_config(recipe)
    for text in [str(recipe)] + expected:
        assert text in str(err.value)

    manifest = tmp_path / "m.csv"
    (tmp_path / "a.mp4").write_bytes(b"x")
    manifest.write_text("video_id,path,subject_id\na,a.mp4,s1\n")
    work = tmp_path / "work"
    code = main(["run", "--pipeline", str(recipe), "--manifest", str(manifest), "--workdir", str(work)])
    assert code == 2
    assert expected[0] in capsys.readouterr().err
    assert not work.exists()


def test_ints_are_accepted_where_floats_are_expected(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[media]\nfps = 25\n")
    assert load_config(recipe).media.fps == 25.0


def test_configuration_doc_has_the_current_key_table():
    from vtfset.recipe import markdown_reference

    doc = (ROOT / "docs" / "configuration.md").read_text()
    assert markdown_reference() in doc, ("docs/configuration.md is out of date: paste "
                                         "`python -c 'from vtfset.recipe import markdown_reference as m; print(m())'`")


def test_the_refusals_docs_configuration_md_shows_are_the_ones_a_user_gets():
    from vtfset.recipe import parse_config

    doc = (Path(__file__).parent.parent / "docs" / "configuration.md").read_text(encoding="utf-8")
    for table, where in (({"probe": {"scan_pakets": True}}, "bad.toml"), ({"media": {"fps": "thirty"}}, ""),
                         ({"media": {"sample_rate": 100}}, ""), ({"smooth": {"weights": [0.5, 0.5]}}, "")):
        with pytest.raises(ConfigError) as refused:
            parse_config(table, where)
        shown = str(refused.value) if where else str(refused.value).split(": ", 1)[1]
        assert f"`{shown}`" in doc


def test_trainer_doc_has_the_current_key_table():
    from vtfset.trainer.config import markdown_reference

    doc = (ROOT / "docs" / "trainer.md").read_text()
    assert markdown_reference() in doc, ("docs/trainer.md is out of date: paste "
                                         "`python -c 'from vtfset.trainer.config import markdown_reference as m; "
                                         "print(m())'`")


def test_the_real_video_recipe_is_the_papers_with_the_bundled_pack():
    """pipelines/real.toml (your own videos, no DECA weights) differs from the paper's recipe only in
    its name and its pack, so the two cannot drift apart; `--pipeline real` names it."""
    from vtfset.recipe import Recipe, recipe_file

    real, paper = Recipe.named("real").config.to_dict(), Recipe.named("vtfset").config.to_dict()
    assert real["encode"]["pack"] == "standin"
    for config in (real, paper):
        config["encode"].pop("pack")
        config.pop("name"), config.pop("description")
    assert real == paper
    assert recipe_file("real") == recipe_path("real")
    with pytest.raises(ConfigError, match="neither a recipe file nor a shipped recipe .*demo, real, vtfset"):
        recipe_file("rael")
