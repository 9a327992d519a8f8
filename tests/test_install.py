"""The install's extras (pyproject.toml, docs/install.md): the queries a reviewer runs load none of the
pipeline's model or renderer libraries, and a command whose extra is missing says in one line which
to install.

Each command runs in a subprocess under tests/blocked_imports.py: the libraries a light install must
not load (torch, pyrender, OpenImageIO, LiteRT, onnxruntime, OpenCV) can be found but not executed,
and Ray, an extra, is absent. Every refused import is reported, caught or not.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

import toystages
from dataset_fixtures import clip_specs, write_dataset
from processes import as_from_a_shell
from vtfset.extras import missing_line
from vtfset.recipe import recipe_path

TESTS = Path(__file__).parent
BLOCKER = TESTS / "blocked_imports.py"
NOT_LOADED = ("torch", "pyrender", "OpenImageIO", "ai_edge_litert", "onnxruntime", "cv2")
ABSENT = ("ray",)


def blocked(tmp_path: Path, *args: str, absent=ABSENT, unloaded=NOT_LOADED, **popen) -> tuple[subprocess.Popen, Path]:
    report = tmp_path / f"refused-{time.monotonic_ns()}.json"
    command = [sys.executable, str(BLOCKER), str(report), ",".join(absent), ",".join(unloaded), "--", *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}, **popen), report


def run_blocked(tmp_path: Path, *args: str, **kwargs) -> tuple[int, str, str, list[str]]:
    proc, report = blocked(tmp_path, *args, **kwargs)
    out, err = proc.communicate(timeout=120)
    return proc.returncode, out, err, json.loads(report.read_text())


def serve_blocked(tmp_path: Path, workdir: Path, paths: list[str]) -> tuple[list[bytes], list[str]]:
    """`vtfset qa serve W --port 0` under the blocker: GET each path, stop it; the bodies and the refusals."""
    proc, report = blocked(tmp_path, "qa", "serve", str(workdir), "--port", "0", "--reviewer", "t",
                           preexec_fn=as_from_a_shell)
    try:
        line = proc.stdout.readline()
        assert line.startswith("review page: http://"), line + proc.stderr.read()
        url = line.split()[2]
        bodies = [urllib.request.urlopen(url + path.lstrip("/"), timeout=30).read() for path in paths]
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the server stops, and atexit writes the report
        proc.communicate(timeout=60)
    return bodies, json.loads(report.read_text())


@pytest.fixture(scope="module")
def probed(tmp_path_factory) -> Path:
    """A workspace of the demo recipe run through its probe stage on two stand-in files (which fail as
    no videos: status has a failure reason to show)."""
    from vtfset.cli import main

    root = tmp_path_factory.mktemp("install")
    videos = toystages.make_videos(root / "in", 2)
    manifest = root / "m.csv"
    manifest.write_text("video_id,path,subject_id\n" + "".join(f"{v.video_id},{v.path},{v.subject_id}\n" for v in videos))
    main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest), "--workdir", str(root / "w"),
          "--until", "probe", "--allow-failures"])
    return root / "w"


def test_status_and_shards_validate_load_no_model_or_renderer(probed, tmp_path):
    """(`qa serve` needs a rendered workspace: the demo's, below. On one run only part of the way a
    query asks the stages never run for their `prepare`, which loads their models: by design, so
    that `status` can say why a stage would be refused.)"""
    code, out, err, refused = run_blocked(tmp_path, "status", str(probed))
    assert (code, refused) == (0, []), err
    assert "probe" in out and "2 failed" in out
    # The blocker sees a load, even one the command survives: `qa defects` (which edits frames)
    # reads OpenCV, a lazy module (vtfset.lazy) loaded at its first use.
    _, _, err, refused = run_blocked(tmp_path, "qa", "defects", "--manifest", str(probed.parent / "m.csv"),
                                     "--out", str(tmp_path / "defects"))
    assert "cv2" in refused, err

    dataset = tmp_path / "dataset"
    write_dataset(dataset, clip_specs(subjects=2, clips_per_subject=1), tmp_path / "audio")
    code, out, err, refused = run_blocked(tmp_path, "shards", "validate", str(dataset))
    assert (code, refused) == (0, []), err
    assert "no problems" in out


@pytest.mark.slow  # reads the demo's workspace (the demo runs once per test run)
def test_the_demo_workspace_is_served_and_checked_without_model_or_renderer(demo_run, tmp_path):
    assert demo_run.code == 0
    work = demo_run.work
    code, out, err, refused = run_blocked(tmp_path, "status", str(work), "--json")
    assert (code, refused) == (0, []), err
    assert all(c["pending"] == 0 and c["failed"] == 0 for c in json.loads(out)["stages"].values())
    code, out, err, refused = run_blocked(tmp_path, "shards", "validate", str(work / "stats" / "dataset"))
    assert (code, refused) == (0, []), err

    (page, clips), refused = serve_blocked(tmp_path, work, ["/", "/api/clips"])
    assert refused == []
    assert b"<html" in page.lower()
    clips = json.loads(clips)["clips"]
    assert len(clips) == 6
    (sheet,), refused = serve_blocked(tmp_path, work, ["/files/" + clips[0]["sheet"]])
    assert refused == [] and len(sheet) > 1000


def test_a_command_whose_extra_is_missing_names_it_in_one_line(tmp_path):
    for args in (["train", "--shards", str(tmp_path / "d"), "--config", "tiny", "--out", str(tmp_path / "run")],
                 ["eval", "--run", str(tmp_path / "run"), "--shards", str(tmp_path / "d")]):
        code, out, err, refused = run_blocked(tmp_path, *args, absent=("torch",), unloaded=())
        assert code == 2 and refused and all(r.startswith("torch") for r in refused)
        assert err == f"error: `vtfset {args[0]}` needs torch, which is not installed: pip install 'vtfset[train]'\n"
    assert not (tmp_path / "run").exists()


def test_the_missing_library_line_names_the_extra_or_the_base_install():
    def missing(name: str) -> ModuleNotFoundError:
        return ModuleNotFoundError(f"No module named {name!r}", name=name)

    assert missing_line(missing("tomli_w"), "models quantize", "tools") == (
        "`vtfset models quantize` needs tomli_w, which is not installed: pip install 'vtfset[tools]'")
    assert missing_line(missing("torch.nn"), "models train-standin", "tools").endswith("pip install 'vtfset[tools]'")
    assert missing_line(missing("torch"), "eval").endswith("pip install 'vtfset[train]'")
    assert "base install" in missing_line(missing("cv2"), "run") and "opencv-contrib-python-headless" in missing_line(
        missing("cv2"), "run")
    assert missing_line(missing("no_such_thing"), "run") is None  # not ours: shown in full
