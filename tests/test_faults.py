"""Hostile and careless input: each class ends with a clear message and the right exit code, never a
traceback, and never with data lost or files written outside the workspace."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import toystages
from processes import as_from_a_shell
from encoder_fixtures import make_pack, named_encoder
from vtfset.cli import main
from vtfset.config import ConfigError
from vtfset.recipe import load_config, recipe_path
from vtfset.packs import PackError, load_pack
from vtfset.manifest import ManifestError, load_manifest
from vtfset.workspace import Workspace, WorkspaceBusy, WorkspaceError

TESTS = Path(__file__).parent
VTFSET = Path(sys.executable).parent / "vtfset"


def starts(ws: Workspace, run: str | None = None) -> Counter:
    return Counter((e["stage"], e["item"]) for e in ws.events()
                   if e["event"] == "start" and (run is None or e["run"] == run))


# -- runner and executor --------------------------------------------------------------------------
@pytest.mark.slow  # subprocesses
def test_a_worker_that_dies_fails_only_its_item_and_is_not_retried_a_third_time(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 4)
    Path(videos[1].path).write_bytes(b"KILL")
    ws = Workspace(tmp_path / "w")
    r = toystages.run(ws.root, videos, workers=2)
    first = r["stages"]["first"]
    assert (first["done"], first["failed"]) == (3, 1) and first["failure_reasons"] == [["worker_died", 1]]
    failure = ws.failure("first", "v01")
    assert "SIGKILL" in failure["message"] and failure["error_type"] == "WorkerDied"
    assert starts(ws)[("first", "v01")] <= 3  # in the pool once, then alone at most twice
    assert r["stages"]["third"]["done"] == 6  # the run went on with a fresh pool


@pytest.mark.slow  # subprocesses
def test_one_worker_finishes_the_running_item_on_ctrl_c(tmp_path):
    env = dict(os.environ, TOY_DELAY="0.6", PYTHONPATH=str(TESTS))
    proc = subprocess.Popen([sys.executable, str(TESTS / "toystages.py"), str(tmp_path / "w"), str(tmp_path / "in"),
                             "6", "1"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    ws = Workspace(tmp_path / "w")
    deadline = time.time() + 60
    while not any(e["event"] == "start" for e in ws.events()) and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)  # the first item is mid-way
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and b"Traceback" not in err
    events = ws.events()
    started = {e["item"] for e in events if e["event"] == "start"}
    done = {e["item"] for e in events if e["event"] == "done"}
    assert started == done and len(done) >= 1, "the running item was abandoned instead of finished"


def _loading(pid: int, library: str) -> bool:
    try:
        return library in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return True  # it has exited already


# Loading vtfset's command line takes seconds on a cold disk; here its import waits until the test has
# sent Ctrl-C, so the signal always lands mid-import, never after a fast machine finished.
SLOW_START = """
import sys, time
from pathlib import Path

marker = Path(sys.argv.pop(1))


class SlowDisk:
    def find_spec(self, name, path=None, target=None):
        if name.startswith("vtfset.") and "numpy" in sys.modules:  # deep in the imports, numpy mapped
            marker.write_text("loading")
            time.sleep(60)
        return None


sys.meta_path.insert(0, SlowDisk())
sys.argv[0] = "vtfset"
from vtfset.entry import main
sys.exit(main())
"""


@pytest.mark.slow  # subprocesses
def test_ctrl_c_while_the_command_starts_exits_130_with_one_line(tmp_path):
    marker = tmp_path / "loading"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_START, str(marker), "status", str(tmp_path)],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, preexec_fn=as_from_a_shell)
    deadline = time.time() + 60
    while not marker.exists() and time.time() < deadline:
        time.sleep(0.01)
    assert _loading(proc.pid, "numpy"), "vtfset's libraries were not loading yet"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()
    assert err.decode().strip().splitlines() == ["interrupted"]


@pytest.mark.parametrize("workers", ["-1", "10000"])
def test_workers_out_of_range_are_refused(tmp_path, capsys, workers):
    manifest = tmp_path / "m.csv"
    manifest.write_text("video_id,path,subject_id\nv,v.mp4,s\n")
    (tmp_path / "v.mp4").write_bytes(b"x")
    code = main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest),
                 "--workdir", str(tmp_path / "w"), "--workers", workers])
    assert code == 2 and f"--workers {workers}" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_the_lock_is_the_workspace_folder_itself(tmp_path):
    ws = Workspace(tmp_path / "w")
    with ws.lock():
        assert list(ws.root.iterdir()) == []  # no lock file that could be deleted to get around it
        with pytest.raises(WorkspaceBusy):
            with Workspace(tmp_path / "w").lock():
                pass


def test_a_foreign_folder_is_refused_and_left_as_it_was(tmp_path, capsys):
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "holiday.jpg").write_bytes(b"precious")
    manifest = tmp_path / "m.csv"
    manifest.write_text("video_id,path,subject_id\nv,v.mp4,s\n")
    (tmp_path / "v.mp4").write_bytes(b"x")
    code = main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest), "--workdir", str(mine)])
    assert code == 2 and "not a vtfset workspace" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == ["holiday.jpg"]
    assert (mine / "holiday.jpg").read_bytes() == b"precious"


def test_a_record_listing_an_unsafe_clip_id_is_a_damaged_workspace_not_a_write_outside(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    record = json.loads(ws.record_path("first", "v00").read_text())
    record["result"]["clips"] = [{"id": "../../escaped", "n": 0}]
    ws.record_path("first", "v00").write_text(json.dumps(record))
    with pytest.raises(Exception, match="damaged workspace: .*record.json: result.clips\\[0\\] has no safe id"):
        toystages.run(ws.root, videos, workers=1)
    assert not (tmp_path / "escaped").exists() and not (ws.root / "escaped").exists()


def test_clips_a_source_no_longer_yields_are_retired_everywhere(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 2)
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    time.sleep(0.01)
    Path(videos[0].path).write_bytes(b"ONE clip now")
    r = toystages.run(ws.root, videos, workers=1)
    assert r["stages"]["third"]["done"] == 3 and r["stages"]["third"]["retired"] == 1
    assert not ws.item_dir("third", "v00-c1").exists()
    assert [p.name.split("-")[:2] for p in (ws.stage_dir("third") / "_retired").iterdir()] == [["v00", "c1"]]
    assert json.loads((ws.item_dir("dataset", "dataset") / "dataset.json").read_text()) == {"s0": 1, "s1": 2}


def test_a_full_disk_at_start_up_is_one_line_and_leaves_no_temporary(tmp_path, capsys, monkeypatch):
    manifest = tmp_path / "m.csv"
    manifest.write_text("video_id,path,subject_id\nv,v.mp4,s\n")
    (tmp_path / "v.mp4").write_bytes(b"x")
    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    code = main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest),
                 "--workdir", str(tmp_path / "w")])
    monkeypatch.setattr(os, "fsync", real_fsync)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "No space left on device" in err
    assert not [p for p in (tmp_path / "w").rglob("*") if p.name.endswith(".tmp")]


@pytest.mark.slow  # subprocesses
def test_failed_items_make_run_exit_1_unless_allowed(tmp_path, capsys):
    manifest = tmp_path / "m.csv"
    manifest.write_text("video_id,path,subject_id\nv,v.mp4,s\n")
    (tmp_path / "v.mp4").write_bytes(b"not a video")
    args = ["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest), "--workdir", str(tmp_path / "w"),
            "--until", "probe"]
    assert main(args) == 1
    assert main(args + ["--allow-failures"]) == 0
    assert "not_a_video" in capsys.readouterr().out


def test_records_are_strict_json(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 1)
    Path(videos[0].path).write_bytes(b"NAN")
    ws = Workspace(tmp_path / "w")
    toystages.run(ws.root, videos, workers=1)
    text = ws.record_path("first", "v00").read_text()
    assert "NaN" not in text and "-0.0" not in text
    assert json.loads(text)["result"] == {"clips": [], "score": None, "zero": 0.0}


@pytest.mark.slow  # subprocesses
def test_status_into_a_closed_pipe_exits_quietly(tmp_path):
    videos = toystages.make_videos(tmp_path / "in", 1)
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"video_id,path,subject_id\nv,{videos[0].path},s\n")
    main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest), "--workdir", str(tmp_path / "w"),
          "--until", "probe", "--allow-failures"])
    out = subprocess.run(f"'{VTFSET}' status '{tmp_path / 'w'}' --json | head -c 10", shell=True,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stderr == "" and out.stdout == '{\n  "workspace"'[:10]


def test_models_check_refuses_a_batch_below_one(tmp_path, capsys):
    model = named_encoder(tmp_path / "m.onnx")
    assert main(["models", "check", str(model), "--batch", "0"]) == 2
    assert "--batch 0" in capsys.readouterr().err


@pytest.mark.parametrize("args, expected", [
    (["bench", "media", "--repeats", "0"], "--repeats 0: expected at least 1"),
    (["qa", "serve", "{tmp}", "--port", "99999"], "--port 99999: expected 0 to 65535"),
    (["models", "train-standin", "--out", "{tmp}"], "exists and is not an empty folder"),
    (["models", "train-standin", "--out", "{tmp}/taken.txt"], "exists and is not an empty folder"),  # a file
    (["models", "train-standin", "--samples", "1", "--out", "{tmp}/new"], "--samples 1: expected at least 2"),
    (["models", "quantize", "standin", "--crops", "{tmp}", "--frames", "0"], "--frames 0: expected at least 1"),
    (["models", "quantize", "{tmp}/nopack", "--crops", "{tmp}"], "no pack.toml"),
])
def test_out_of_range_command_options_are_one_line_before_any_work(tmp_path, capsys, args, expected):
    (tmp_path / "taken.txt").write_text("not a pack")
    assert main([a.format(tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.txt"]  # nothing written


@pytest.mark.parametrize("pack_toml, expected", [
    ("garbage [[[", "not valid TOML"),
    ('kind = "standin"\nname = "x"\nversion = "1"\n[files.encoder]\npath = "gone.onnx"\nsha256 = "00"\n',
     "gone.onnx is missing"),
])
def test_models_quantize_on_a_damaged_pack_is_one_line(tmp_path, capsys, pack_toml, expected):
    (tmp_path / "pack").mkdir()
    (tmp_path / "pack" / "pack.toml").write_text(pack_toml)
    assert main(["models", "quantize", str(tmp_path / "pack"), "--crops", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in (tmp_path / "pack").iterdir()) == ["pack.toml"]


# -- config ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("body, expected", [
    ("[track]\ndetect_score = nan\n", "track.detect_score: got nan, expected finite numbers"),
    ("[track]\nmax_gap_s = inf\n", "track.max_gap_s: got inf"),
    ("[smooth]\nweights = [1e308, 1e308, 1e308, 1e308]\n", "smooth.weights: got"),
    ("[smooth]\nweights = [0.1, nan, 0.3, 0.4]\n", "smooth.weights: got"),
    ("[smooth]\noffsets = [-3.0, -2, -1, 0]\n", "smooth.offsets: got [-3.0, -2, -1, 0], expected integer"),
    ("[smooth]\nsavgol_length = 8\n", "smooth.savgol_length: got 8, expected an odd length"),
    ("[smooth]\nsavgol_length = 5\nsavgol_order = 5\n", "smooth.savgol_order: got 5, expected below"),
    ("[encode]\nbatch_size = 2.0\n", "encode.batch_size: got 2.0 (float), expected int"),
])
def test_non_finite_and_malformed_numbers_are_refused(tmp_path, body, expected):
    recipe = tmp_path / "r.toml"
    recipe.write_text(body)
    with pytest.raises(ConfigError, match=None) as e:
        load_config(recipe)
    assert expected in str(e.value) and str(recipe) in str(e.value)


def test_a_binary_recipe_is_a_clear_error(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    with pytest.raises(ConfigError, match="not a text recipe"):
        load_config(recipe)


# -- model packs ----------------------------------------------------------------------------------
def test_a_pack_path_is_relative_to_the_recipe_not_the_current_directory(tmp_path, monkeypatch):
    make_pack(tmp_path / "recipes" / "mypack", named_encoder(tmp_path / "n.onnx"))
    (tmp_path / "recipes" / "r.toml").write_text('[encode]\npack = "mypack"\n')
    monkeypatch.chdir(tmp_path)
    config = load_config(tmp_path / "recipes" / "r.toml")
    assert load_pack(config.encode.pack).root == tmp_path / "recipes" / "mypack"


@pytest.mark.parametrize("path", ["../outside.onnx", "/etc/passwd", "link.onnx"])
def test_pack_files_must_stay_inside_the_pack(tmp_path, path):
    pack = make_pack(tmp_path / "pack", named_encoder(tmp_path / "n.onnx"))
    (tmp_path / "outside.onnx").write_bytes(b"x")
    (pack / "link.onnx").symlink_to(tmp_path / "outside.onnx")
    text = (pack / "pack.toml").read_text().replace('path = "encoder.onnx"', f'path = "{path}"')
    (pack / "pack.toml").write_text(text)
    with pytest.raises(PackError, match="inside the pack folder|outside the pack folder"):
        load_pack(pack, verify=False)


def _recipe_with_pack(tmp_path: Path, pack: Path) -> Path:
    recipe = tmp_path / "r.toml"
    recipe.write_text(f'[encode]\npack = "{pack}"\n')
    return recipe


@pytest.mark.parametrize("damage", ["shape", "unloadable"])
def test_a_broken_pack_refuses_the_run_before_any_media_work(tmp_path, capsys, damage):
    pack = make_pack(tmp_path / "pack", named_encoder(tmp_path / "n.onnx"))
    if damage == "shape":
        (pack / "pack.toml").write_text('kind = "standin"\nfiles = "encoder.onnx"\n')
    else:
        (pack / "encoder.onnx").write_bytes(b"not onnx at all")
        text = (pack / "pack.toml").read_text()
        import hashlib
        digest = hashlib.sha256(b"not onnx at all").hexdigest()
        lines = text.splitlines()
        i = lines.index("[files.encoder]")
        lines[i + 2] = f'sha256 = "{digest}"'
        (pack / "pack.toml").write_text("\n".join(lines) + "\n")
    videos = toystages.make_videos(tmp_path / "in", 1)
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"video_id,path,subject_id\nv,{videos[0].path},s\n")
    code = main(["run", "--pipeline", str(_recipe_with_pack(tmp_path, pack)), "--manifest", str(manifest),
                 "--workdir", str(tmp_path / "w")])
    out, err = capsys.readouterr()
    assert code == 2 and "encode" in err
    assert ("files: got 'encoder.onnx' (str), expected a table" in err) if damage == "shape" else ("onnxruntime cannot load" in err)
    assert "refused" in out and not (tmp_path / "w" / "probe").exists()  # nothing ran
    assert main(["status", str(tmp_path / "w")]) == 0
    assert "refused" in capsys.readouterr().out


def test_status_of_a_run_with_until_shows_only_the_stages_it_asked_for(tmp_path, capsys):
    videos = toystages.make_videos(tmp_path / "in", 1)
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"video_id,path,subject_id\nv,{videos[0].path},s\n")
    main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(manifest), "--workdir", str(tmp_path / "w"),
          "--until", "probe", "--allow-failures"])
    capsys.readouterr()
    assert main(["status", str(tmp_path / "w"), "--json"]) == 0
    assert list(json.loads(capsys.readouterr().out)["stages"]) == ["probe"]


# -- manifests ------------------------------------------------------------------------------------
def _jsonl(tmp_path: Path, *rows: dict) -> Path:
    (tmp_path / "v.mp4").write_bytes(b"x")
    path = tmp_path / "m.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.mark.parametrize("row, expected", [
    ({"video_id": None, "path": "v.mp4", "subject_id": "s"}, "missing video_id"),
    ({"video_id": 7, "path": "v.mp4", "subject_id": "s"}, "video_id is 7 (int), expected a string"),
    ({"video_id": "v", "path": ["v.mp4"], "subject_id": "s"}, "path is [\"v.mp4\"] (list), expected a string"),
    ({"video_id": "v", "path": "v.mp4", "subject_id": {"n": 1}}, "subject_id is {\"n\": 1} (dict)"),
    ({"video_id": "v", "path": "v.mp4", "subject_id": "s", "start": True}, "start is true, expected seconds"),
    ({"video_id": "v", "path": "v.mp4", "subject_id": "../up"}, "subject_id '../up' is unsafe"),
    ({"video_id": "v", "path": "x" * 300 + ".mp4", "subject_id": "s"}, "File name too long"),
])
def test_bad_jsonl_values_are_refused_on_their_line(tmp_path, row, expected):
    with pytest.raises(ManifestError) as e:
        load_manifest(_jsonl(tmp_path, row))
    assert any(expected in p and ":1:" in p for p in e.value.problems), e.value.problems


def test_null_optional_fields_mean_absent_and_a_workspace_manifest_feeds_back(tmp_path):
    path = _jsonl(tmp_path, {"video_id": "v", "path": "v.mp4", "subject_id": "s", "start": None, "split": None,
                             "license": None})
    (video,) = load_manifest(path)
    assert video.start is None and video.split is None
    ws = Workspace(tmp_path / "w")
    ws.save_snapshot({"config": {}}, [video.to_dict()])
    assert load_manifest(ws.manifest_path) == [video]


def test_a_csv_with_a_duplicate_column_is_refused(tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"x")
    path = tmp_path / "m.csv"
    path.write_text("video_id,path,subject_id,path\nv,v.mp4,s,other.mp4\n")
    with pytest.raises(ManifestError) as e:
        load_manifest(path)
    assert any("column 'path' appears 2 times" in p for p in e.value.problems)


# -- model files ----------------------------------------------------------------------------------
def test_export_deca_on_a_file_that_is_not_a_torch_checkpoint_says_so(tmp_path, capsys):
    import pickle
    import numpy as np
    from test_flame_loader import flame_arrays, write_flame

    flame = tmp_path / "generic_model.pkl"
    write_flame(flame, flame_arrays(np.random.default_rng(0)))
    for name, content in (("notes.tar", b"just text"), ("arrays.pkl", pickle.dumps({"E_flame": np.zeros(3)}))):
        (tmp_path / name).write_bytes(content)
        code = main(["models", "export-deca", "--checkpoint", str(tmp_path / name), "--flame", str(flame),
                     "--out", str(tmp_path / f"out-{name}")])
        err = capsys.readouterr().err
        assert code == 2 and "not a torch checkpoint" in err and "pickle code" not in err, err


@pytest.mark.parametrize("shape", [(10**7, 10**7), (5, -1), (5,), "big"])
def test_a_sparse_field_with_an_implausible_shape_is_refused_before_allocating(shape):
    from vtfset.heads.safe_pickle import _dense

    state = {"_shape": shape, "data": np.ones(2), "indices": np.array([0, 1]), "indptr": np.array([0, 1, 2])}
    with pytest.raises(TypeError, match="sparse matrix"):
        _dense(state, "csr")


def test_a_sparse_field_whose_indices_leave_its_shape_is_refused():
    from vtfset.heads.safe_pickle import _dense

    state = {"_shape": (2, 3), "data": np.ones(2), "indices": np.array([0, 7]), "indptr": np.array([0, 1, 2])}
    with pytest.raises(TypeError, match="do not fit"):
        _dense(state, "csr")


@pytest.mark.parametrize("row, expected", [
    ({"video_id": "v", "path": "/x.mp4", "subject_id": "s", "start": "3"}, "manifest.jsonl:1: start: got '3' (str)"),
    ({"video_id": "v", "path": "/x.mp4", "subject_id": "s", "colour": "red"}, "manifest.jsonl:1: colour: unknown key"),
    ({"video_id": "v", "path": "/x.mp4"}, "manifest.jsonl:1: subject_id"),
])
def test_a_workspace_whose_stored_rows_were_edited_is_refused_naming_the_line_and_key(tmp_path, row, expected):
    from vtfset.recipe import load_workspace

    ws = Workspace(tmp_path / "w")
    ws.root.mkdir()
    ws.save_snapshot({"config": {}}, [row])
    with pytest.raises(WorkspaceError, match="damaged workspace") as refused:
        load_workspace(ws.root)
    assert expected in str(refused.value) and len(str(refused.value).splitlines()) == 1


@pytest.mark.parametrize("option, words", [
    (["--components", "-3"], "--components: got -3, expected a value in [1, 16]"),
    (["--components", "1000000"], "--components: got 1000000"),
    (["--ridge", "nan"], "--ridge: got nan, expected finite numbers"),
    (["--ridge", "-1"], "--ridge: got -1.0, expected a value in [0.0, 100.0]"),
    (["--shift", "inf"], "--shift: got inf"),
    (["--shift", "1e9"], "--shift: got 1000000000.0, expected a value in [0.01, 2.0]"),
])
def test_sync_model_options_out_of_range_are_one_line(tmp_path, capsys, option, words):
    assert main(["qa", "sync-model", "--workdir", str(tmp_path), *option]) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1


def test_the_same_workspace_twice_is_refused(tmp_path, capsys):
    assert main(["qa", "sync-model", "--workdir", str(tmp_path), "--workdir", str(tmp_path) + "/"]) == 2
    assert "is given twice" in capsys.readouterr().err


@pytest.mark.parametrize("linked", ["second", "workspace.json"])
def test_a_stage_folder_or_workspace_file_linked_out_of_the_workspace_is_refused(tmp_path, linked):
    """`ln -s elsewhere W/fit` once made a run write every fit output there and delete a user's file
    in it (issue 44): now the run is refused before it writes anything."""
    videos = toystages.make_videos(tmp_path / "in", 3)
    work = tmp_path / "w"
    toystages.run(work, videos, workers=1)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "mine.txt").write_text("keep me")
    target = work / linked
    if target.is_dir():
        shutil.rmtree(target)
    target.unlink(missing_ok=True)
    target.symlink_to(elsewhere if target.name == "second" else elsewhere / "w.json")
    with pytest.raises(WorkspaceError, match="outside the workspace"):
        toystages.run(work, videos, workers=1)
    assert sorted(p.name for p in elsewhere.iterdir()) == ["mine.txt"]


@pytest.mark.parametrize("odd", ["fifo", "zero"])
def test_a_fifo_or_a_device_as_a_workspace_file_recipe_or_manifest_is_one_line_not_a_hang(tmp_path, capsys, odd):
    """`status W` hung on a FIFO workspace.json and ate gigabytes on a link to /dev/zero; so did a
    manifest or recipe of either (issue 44). Each is refused in one line naming the file."""
    def make(path: Path) -> Path:
        if odd == "fifo":
            os.mkfifo(path)
        else:
            path.symlink_to("/dev/zero")
        return path

    work = tmp_path / "w"
    work.mkdir()
    make(work / "workspace.json")
    assert main(["status", str(work)]) == 2
    err = capsys.readouterr().err
    assert "workspace.json: not a regular file" in err and len(err.strip().splitlines()) == 1
    recipe, manifest = make(tmp_path / "r.toml"), make(tmp_path / "m.csv")
    assert main(["run", "--pipeline", str(recipe), "--manifest", str(tmp_path / "none.csv"), "--workdir",
                 str(tmp_path / "w2")]) == 2
    assert "r.toml: not a regular file" in capsys.readouterr().err
    with pytest.raises(ManifestError, match="(m.csv|dev/zero): not a regular file"):
        load_manifest(manifest)
