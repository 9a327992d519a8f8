"""The encode stage and its contract: named and packed models, refusals before any clip runs, and
per-clip failures for bad crops or non-finite outputs."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from encoder_fixtures import bad_encoder, greedy_encoder, lying_encoder, make_pack, named_encoder, packed_encoder
from pipeline_fixtures import RECIPE
from vtfset.cli import main
from vtfset.encoder.contract import OUTPUTS, PACKED_ORDER, Encoder
from vtfset.stages import stage_names
from vtfset.recipe import finished, output_path
from vtfset.workspace import Workspace

pytestmark = pytest.mark.slow  # most tests here share the probe..smooth workspace (conftest `cropped`)


def run_with(root: Path, tmp: Path, pack: Path) -> tuple[int, Workspace]:
    work = tmp / "work"
    shutil.copytree(root / "work", work)
    recipe = tmp / "recipe.toml"
    recipe.write_text(RECIPE.format(pack=pack))
    code = main(["run", "--pipeline", str(recipe), "--manifest", str(root / "manifest.csv"), "--workdir", str(work), "--until", "smooth"])
    return code, Workspace(work)


def clips(ws: Workspace) -> list[str]:
    return sorted(finished(ws.root, "crop"))


def path(ws: Workspace, stage: str, clip: str, role: str) -> Path:
    return output_path(ws.root, stage, clip, role)


def test_coefficients_follow_the_contract(cropped):
    ws = Workspace(cropped / "work")
    assert clips(ws) and sorted(finished(ws.root, "encode")) == clips(ws)
    for clip in clips(ws):
        n = ws.record("crop", clip)["result"]["frames"]
        with np.load(path(ws, "encode", clip, "coefficients")) as z:
            for name, width in OUTPUTS.items():
                assert z[name].shape == (n, width) and z[name].dtype == np.float32
            # The 224 transform is the crop transform followed by the 512 -> 224 scaling.
            with np.load(path(ws, "crop", clip, "arrays")) as c:
                src = np.concatenate([c["box"][:, :2], np.ones((n, 1))], 1)
                via_crop = np.einsum("ij,nj->ni", z["crop224_from_crop"], np.einsum("nij,nj->ni", c["transform"], src))
            direct = np.einsum("nij,nj->ni", z["crop224_from_source"], src)
            assert np.allclose(direct, via_crop)
            centre = z["crop224_from_crop"] @ [255.5, 255.5, 1]
            assert np.allclose(centre[:2], 111.5)  # the crop's centre is the 224 image's centre


def _outputs(model: Path, images: np.ndarray) -> dict[str, np.ndarray]:
    return Encoder.load(model, threads=1)(images)


def test_packed_layout_is_sliced_into_the_named_arrays_by_value(tmp_path):
    images = np.random.default_rng(0).random((3, 3, 224, 224), dtype=np.float32)
    named = _outputs(named_encoder(tmp_path / "named.onnx"), images)
    packed = _outputs(packed_encoder(tmp_path / "packed.onnx"), images)
    for name in OUTPUTS:
        assert np.allclose(packed[name], named[name], atol=1e-5), name
    # The comparison can fail: a model whose packed groups come in another order gives other values.
    order = list(PACKED_ORDER)
    order[1], order[2] = order[2], order[1]  # tex and exp, both 50 wide
    swapped = _outputs(packed_encoder(tmp_path / "swapped.onnx", tuple(order)), images)
    assert not np.allclose(swapped["exp"], named["exp"], atol=1e-5)


def test_a_new_pack_reruns_encode_not_crop(cropped, tmp_path):
    pack = make_pack(tmp_path / "pack", packed_encoder(tmp_path / "packed.onnx"))
    code, ws = run_with(cropped, tmp_path, pack)
    assert code == 0
    clip = clips(ws)[0]
    with np.load(path(ws, "encode", clip, "coefficients")) as z, \
            np.load(path(Workspace(cropped / "work"), "encode", clip, "coefficients")) as ref:
        assert all(np.allclose(z[k], ref[k], atol=1e-4) for k in OUTPUTS)  # the same model, packed
    assert ws.record("encode", clip)["run"] != Workspace(cropped / "work").record("encode", clip)["run"], \
        "a new pack must rerun encode"
    assert ws.record("crop", clip) == Workspace(cropped / "work").record("crop", clip), "crop must not rerun"


def test_pack_on_the_command_line_is_taken_from_the_current_directory_and_kept_for_reruns(cropped, tmp_path,
                                                                                          monkeypatch, capsys):
    make_pack(tmp_path / "packs" / "mine", named_encoder(tmp_path / "named.onnx"))
    work = tmp_path / "work"
    shutil.copytree(cropped / "work", work)
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(RECIPE.format(pack="standin"))
    monkeypatch.chdir(tmp_path / "packs")  # where `export-deca --out mine` would have written it
    args = ["run", "--pipeline", str(recipe), "--manifest", str(cropped / "manifest.csv"), "--workdir", str(work),
            "--until", "encode"]
    assert main(args + ["--pack", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert main(args + ["--pack", "mine"]) == 0
    ws = Workspace(work)
    clip = clips(ws)[0]
    first = ws.record("encode", clip)
    assert first["result"]["pack"]["name"] == "test-pack", first["result"]["pack"]
    # `run --workdir W` alone: the recorded recipe, manifest and pack; nothing is stale.
    capsys.readouterr()
    assert main(["run", "--workdir", str(work), "--until", "encode"]) == 0
    assert f"recorded recipe {recipe}" in capsys.readouterr().out
    assert ws.record("encode", clip)["run"] == first["run"]
    assert main(["run", "--workdir", str(tmp_path / "new"), "--until", "encode"]) == 2
    assert "--pipeline and --manifest needed" in capsys.readouterr().err


def test_model_missing_the_contract_is_refused_before_any_clip(cropped, tmp_path, capsys):
    pack = make_pack(tmp_path / "pack", bad_encoder(tmp_path / "bad.onnx"))
    work = tmp_path / "work"
    shutil.copytree(cropped / "work", work)
    shutil.rmtree(work / "encode")
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(RECIPE.format(pack=pack))
    code = main(["run", "--pipeline", str(recipe), "--manifest", str(cropped / "manifest.csv"), "--workdir", str(work), "--until", "smooth"])
    err = capsys.readouterr().err
    assert code == 2
    assert "output 'exp': shape [2, 10], expected ['N', 50]" in err and "output 'detail': missing" in err
    assert not (work / "encode").exists() or not any((work / "encode").glob("*/record.json"))
    assert clips(Workspace(work)) == clips(Workspace(cropped / "work")), "earlier work is kept"


def test_a_model_whose_real_outputs_differ_from_its_declared_ones_is_refused_before_any_clip(cropped, tmp_path,
                                                                                              capsys):
    lying = lying_encoder(tmp_path / "lying.onnx")
    assert main(["models", "check", str(lying)]) == 1
    assert "output 'shape': returned [2, 7], expected [2, 100]" in capsys.readouterr().out
    code, ws = run_with(cropped, tmp_path, make_pack(tmp_path / "pack", lying))
    err = capsys.readouterr().err
    assert code == 2 and "output 'shape': returned [2, 7]" in err, err
    before = {p.relative_to(cropped): p.read_bytes() for p in (cropped / "work" / "encode").glob("*/record.json")}
    after = {p.relative_to(tmp_path): p.read_bytes() for p in (ws.root / "encode").glob("*/record.json")}
    assert before == after, "no clip was encoded: the earlier records stand"


def test_models_check_fails_an_encoder_that_gives_nan(tmp_path, capsys):
    """`models check` said "contract: met" for an all-NaN encoder, whose clips the encode stage
    then refused one by one (issue 44)."""
    assert main(["models", "check", str(named_encoder(tmp_path / "nan.onnx", nan_after=0.0)), "--batch", "2"]) == 1
    out = capsys.readouterr().out
    assert "= nan (frame 0): expected finite values within +-1000" in out and "contract: met" not in out


def test_models_check_runs_the_model_under_a_memory_limit(tmp_path, capsys):
    """A graph that allocates 2 GiB for two frames, from a size computed at run time: `models check`
    runs it in a child process under the limit, so the allocation fails there, in one line."""
    greedy = greedy_encoder(tmp_path / "greedy.onnx")
    assert main(["models", "check", str(greedy), "--batch", "2", "--memory-mb", "512"]) == 1
    out = capsys.readouterr().out
    assert "running it on 2 frames needs more than the limit of 512 MB beyond the loaded model" in out, out
    assert "Traceback" not in out and "timing:" not in out
    assert main(["models", "check", str(named_encoder(tmp_path / "n.onnx")), "--batch", "2"]) == 0
    assert "MB peak for a batch of 2, model included (checked under a limit of 4096 MB" in capsys.readouterr().out
    assert main(["models", "check", str(greedy), "--memory-mb", "10"]) == 2
    assert "--memory-mb 10: expected at least 64" in capsys.readouterr().err


def test_damaged_pack_is_refused(cropped, tmp_path, capsys):
    pack = make_pack(tmp_path / "pack", named_encoder(tmp_path / "named.onnx"))
    with open(pack / "encoder.onnx", "ab") as f:
        f.write(b"\0")
    code, _ = run_with(cropped, tmp_path, pack)
    err = capsys.readouterr().err
    assert code == 2 and "files.encoder: encoder.onnx has sha256" in err and "changed or damaged" in err


def test_non_finite_output_fails_the_clip_with_its_frame(cropped, tmp_path):
    pack = make_pack(tmp_path / "pack", named_encoder(tmp_path / "nan.onnx", nan_after=0.0))
    code, ws = run_with(cropped, tmp_path, pack)
    assert code == 1  # some items failed
    failure = ws.failure("encode", clips(ws)[0])
    assert failure["reason"] == "non_finite" and "at frame 0" in failure["message"]


def test_crop_video_that_ends_early_fails_that_clip_only(cropped, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(cropped / "work", work)
    shutil.rmtree(work / "encode")
    ws = Workspace(work)
    first, second = clips(ws)[:2]
    video = path(ws, "crop", first, "video")
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(RECIPE.format(pack=cropped / "pack-named"))
    assert main(["run", "--pipeline", str(recipe), "--manifest", str(cropped / "manifest.csv"), "--workdir", str(work), "--until", "smooth"]) == 1
    assert ws.failure("encode", first)["reason"] in ("crop_ended_early", "undecodable")
    assert ws.record("encode", second) is not None


def test_models_check_reports_good_and_bad_models(tmp_path, capsys):
    assert main(["models", "check", str(named_encoder(tmp_path / "n.onnx"))]) == 0
    out = capsys.readouterr().out
    assert "contract: met (named layout)" in out and "dynamic batch: yes" in out and "frames/s" in out
    assert main(["models", "check", str(packed_encoder(tmp_path / "p.onnx"))]) == 0
    assert "contract: met (packed layout)" in capsys.readouterr().out
    assert main(["models", "check", str(bad_encoder(tmp_path / "b.onnx"))]) == 1
    out = capsys.readouterr().out
    assert "contract: NOT met" in out and "dynamic batch: no" in out
    (tmp_path / "junk.onnx").write_text("not a model")
    assert main(["models", "check", str(tmp_path / "junk.onnx")]) == 1
    assert "onnxruntime cannot load it" in capsys.readouterr().out


def test_status_reports_the_encode_stage(cropped, capsys):
    assert main(["status", str(cropped / "work"), "--json"]) == 0
    stages = json.loads(capsys.readouterr().out)["stages"]
    names = stage_names()
    assert list(stages) == names[:names.index("smooth") + 1]  # the stages the run asked for
    assert stages["encode"]["outputs"]["coefficients"]["kind"] == "npz"
    assert stages["smooth"]["done"] == stages["encode"]["done"] == stages["crop"]["done"] > 0
    # The runner kept each stage's figures of the run that did its items (no events.jsonl parsing).
    crop = stages["crop"]["last_run"]
    frames = sum(r.result["frames"] for r in finished(cropped / "work", "crop").values())
    assert crop["items"] == stages["crop"]["done"] and crop["failed"] == 0 and crop["frames"] == frames
    assert crop["wall_s"] >= crop["busy_s"] > 0 and crop["item_seconds"] >= crop["busy_s"]
    assert crop["frames_per_s"] == pytest.approx(frames / crop["busy_s"], rel=0.01)
    assert crop["frames_per_worker_s"] == pytest.approx(frames / crop["item_seconds"], rel=0.01)
    assert crop["run_wall_s"] >= crop["wall_s"]
    assert 0 < crop["busy_share"] <= 1 and crop["item_s"]["max"] >= crop["item_s"]["median"] > 0
    assert stages["encode"]["last_run"]["run"] == crop["run"]


def test_status_and_dataset_queries_need_no_pack_once_run_and_verify_checks_it(cropped, tmp_path, capsys):
    """A reviewer has the workspace, not the (licensed) pack: the queries plan from what the run's
    prepare stored; --verify loads the pack again and so sees that it is gone."""
    pack = make_pack(tmp_path / "pack", named_encoder(tmp_path / "named.onnx"))
    code, ws = run_with(cropped, tmp_path, pack)
    assert code == 0
    shutil.rmtree(pack)
    capsys.readouterr()
    assert main(["status", str(ws.root), "--json"]) == 0
    stages = json.loads(capsys.readouterr().out)["stages"]
    assert stages["encode"]["done"] == stages["smooth"]["done"] == stages["crop"]["done"] > 0
    assert sorted(finished(ws.root, "smooth")) == clips(ws)
    assert main(["status", str(ws.root), "--json", "--verify"]) == 0
    stages = json.loads(capsys.readouterr().out)["stages"]
    assert "encode:" in stages["encode"]["refused"] and str(pack) in stages["encode"]["refused"]


def test_int8_variant_is_calibrated_on_crops_and_selectable(cropped, tmp_path):
    pack = make_pack(tmp_path / "pack", named_encoder(tmp_path / "named.onnx"))
    assert main(["models", "quantize", str(pack), "--crops", str(cropped / "work"), "--frames", "32"]) == 0
    assert "[files.encoder_int8]" in (pack / "pack.toml").read_text()
    work = tmp_path / "work"
    shutil.copytree(cropped / "work", work)
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(RECIPE.format(pack=pack).replace("batch_size = 16", "batch_size = 16\nprecision = \"int8\""))
    assert main(["run", "--pipeline", str(recipe), "--manifest", str(cropped / "manifest.csv"), "--workdir", str(work), "--until", "smooth"]) == 0
    ws, ref = Workspace(work), Workspace(cropped / "work")
    clip = clips(ws)[0]
    assert ws.record("encode", clip)["result"]["precision"] == "int8"
    with np.load(path(ws, "encode", clip, "coefficients")) as q, \
            np.load(path(ref, "encode", clip, "coefficients")) as f:
        for name in OUTPUTS:
            scale = np.abs(f[name]).max() + 1e-6
            assert np.abs(q[name] - f[name]).max() < 0.1 * scale, name  # close to fp32, not equal


def test_auto_precision_runs_int8_only_on_a_cpu_with_vnni_or_amx(cropped, tmp_path, monkeypatch):
    from vtfset.recipe import parse_config
    from vtfset.encoder import precision
    from vtfset.runner import ConfigView
    from vtfset.stages import encode

    plain = make_pack(tmp_path / "plain", named_encoder(tmp_path / "named.onnx"))
    with_int8 = make_pack(tmp_path / "with-int8", named_encoder(tmp_path / "named8.onnx"))
    assert main(["models", "quantize", str(with_int8), "--crops", str(cropped / "work"), "--frames", "16"]) == 0

    def asked(pack: Path) -> str:
        config = parse_config({"encode": {"pack": str(pack)}})  # precision left at its default, "auto"
        return encode.prepare(ConfigView(config, encode.STAGE.sections), tmp_path)["precision"]

    for flags, with_pack, expected in ((set(), with_int8, "fp32"), ({"avx512_vnni"}, with_int8, "int8"),
                                       ({"amx_int8"}, with_int8, "int8"), ({"avx_vnni"}, plain, "fp32")):
        monkeypatch.setattr(precision, "cpu_features", lambda flags=flags: frozenset(flags | {"avx2"}))
        assert asked(with_pack) == expected, (flags, with_pack.name)
    assert precision.effective("fp32", True) == "fp32" and precision.effective("int8", False) == "int8"
