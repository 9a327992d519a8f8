import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def astronaut_videos(tmp_path_factory):
    """Two short real-face videos made with PyAV, shared by the tests that only read them."""
    from vtfset.synth.astronaut import AstronautVideo, write_video

    folder = tmp_path_factory.mktemp("astronaut")
    return [write_video(folder / f"good-{i}.mp4", AstronautVideo(seconds=1.0, seed=i)) for i in range(2)]


@pytest.fixture(scope="session")
def cropped(tmp_path_factory):
    """Two short videos taken through probe..smooth once with a tiny named encoder; tests copy the
    workspace (and run on with --until smooth)."""
    from encoder_fixtures import make_pack, named_encoder
    from pipeline_fixtures import RECIPE
    from vtfset.cli import main
    from vtfset.manifest import Video, write_manifest_csv
    from vtfset.synth.astronaut import AstronautVideo, write_video

    root = tmp_path_factory.mktemp("encode")
    rows = [Video(f"v{i}", str(write_video(root / f"v{i}.mp4", AstronautVideo(seconds=1.5, seed=i))), f"s{i}")
            for i in range(2)]
    write_manifest_csv(root / "manifest.csv", rows)
    pack = make_pack(root / "pack-named", named_encoder(root / "named.onnx"))
    (root / "recipe.toml").write_text(RECIPE.format(pack=pack))
    assert main(["run", "--pipeline", str(root / "recipe.toml"), "--manifest", str(root / "manifest.csv"),
                 "--workdir", str(root / "work"), "--until", "smooth"]) == 0
    return root


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """`vtfset demo` run once per test run, as the README's first command: its exit code, what it
    printed and its workspace. Tests only read it (a test that changes a workspace copies it)."""
    import contextlib
    import io
    from types import SimpleNamespace

    from vtfset.cli import main

    work = tmp_path_factory.mktemp("demo") / "vtfset-demo"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["demo", "--workdir", str(work)])
    return SimpleNamespace(code=code, out=printed.getvalue(), work=work)
