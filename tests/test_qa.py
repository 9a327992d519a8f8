"""The render stage's library: metrics on a clip whose truth is known, the files it writes, bad
input, frame choice, flags, and the decision log."""

from __future__ import annotations

import json
import os
import threading
import warnings
from dataclasses import replace

import av
import numpy as np
import OpenImageIO as oiio
import pytest

from vtfset.packs import load_pack
from vtfset.qa import (ClipFiles, ClipInputError, Decision, DecisionError, DecisionLogWarning, FlagThresholds,
                       RenderConfig, RenderModel, append_decision, export, load_decisions, render_clip)
from vtfset.qa.decisions import now
from vtfset.bench.clip import KnownClip, write_known_clip
from vtfset.qa.inputs import load_clip
from vtfset.qa.metrics import bridged_frames, choose_frames, clip_metrics, crop_view, flags, model_landmarks, project
from vtfset.qa.panels import PanelRenderer, Subdivision
from vtfset.qa.render import crop_frames

SIZE = 128
FAST = RenderConfig(sample_frames=3, worst_frames=2, worst_min_gap_s=0.05, detail_subdivisions=1, sheet_panel_px=64)


@pytest.fixture(scope="module")
def model():
    return RenderModel.from_pack(load_pack("standin"))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_known_clip(tmp_path_factory.mktemp("clip"), KnownClip(frames=10, size=SIZE), subject="s1")


def copy_clip(clip: ClipFiles, folder, **changes) -> ClipFiles:
    """The fixture clip's files copied to folder, with arrays of the smoothed file replaced."""
    import shutil

    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name in ("crop_video", "crop_arrays", "raw", "smoothed", "audio"):
        paths[name] = folder / f"{name}{getattr(clip, name).suffix}"
        shutil.copyfile(getattr(clip, name), paths[name])
    if changes:
        with np.load(paths["smoothed"]) as z:
            arrays = {k: z[k] for k in z.files}
        arrays.update(changes)
        np.savez(paths["smoothed"], **arrays)
    return replace(clip, **paths)


def test_the_metrics_find_the_head_on_the_face_and_lose_it_when_the_camera_is_off(clip, model):
    arrays = load_clip(clip)
    good = clip_metrics(arrays, model.head, SIZE, FlagThresholds())["clip"]
    assert good["landmark_error"] < 0.02  # the fixture's detections are the model's points plus 0.5 px noise
    cam = arrays.smoothed["cam"].copy()
    cam[:, 1] += 0.05  # tx: the head shifted by 0.05 * s / 2 of the crop, about a quarter of a face
    moved = replace(arrays, smoothed={**arrays.smoothed, "cam": cam})
    bad = clip_metrics(moved, model.head, SIZE, FlagThresholds())["clip"]
    assert bad["landmark_error"] > 0.15
    raised, _, suspicion = flags(bad, FlagThresholds())
    assert "landmark_error" in raised and suspicion > 1


def test_a_fit_that_shakes_is_flagged_far_past_the_jitter_threshold_and_a_steady_one_is_far_below(clip, model):
    """The defect the jitter flag is for: the fitted head trembling on a still face. Its threshold
    sits 1.5x above the good real clips' largest jitter; a clean clip reads at most 0.7x of it
    (here far less) and a head shaken by a sixth of a degree and a fifth of a pixel a frame at
    least 1.4x (issue 39: no outcome within a few percent of a threshold)."""
    arrays = load_clip(clip)
    threshold = FlagThresholds().jitter
    steady = clip_metrics(arrays, model.head, SIZE, FlagThresholds())["clip"]
    assert steady["jitter"] <= 0.7 * threshold, steady["jitter"]
    rng = np.random.default_rng(0)
    n = len(arrays.smoothed["pose"])
    pose, cam = arrays.smoothed["pose"].copy(), arrays.smoothed["cam"].copy()
    pose[:, :3] += rng.normal(0, np.radians(0.15), (n, 3))
    cam[:, 1:] += rng.normal(0, 0.0008, (n, 2))  # about a fifth of a 512-crop pixel
    shaking = replace(arrays, smoothed={**arrays.smoothed, "pose": pose, "cam": cam})
    shaken = clip_metrics(shaking, model.head, SIZE, FlagThresholds())["clip"]
    assert shaken["jitter"] >= 1.4 * threshold, shaken["jitter"]
    assert "jitter" in flags(shaken, FlagThresholds())[0]


def test_the_overlay_lands_on_the_rendered_head(clip, model):
    """With alpha 1 the overlay re-renders the fixture's own head over it: the pixels agree."""
    arrays = load_clip(clip)
    sm = arrays.smoothed
    k, crop = next(crop_frames(clip.crop_video, {4}))
    with PanelRenderer(model, 0) as renderer:
        vertices = renderer.posed(sm, k)
        view = crop_view(sm["cam"][k], arrays.crop224_from_crop, SIZE)
        same = renderer.overlay(crop, vertices, sm["tex"][k], sm["light"][k], view, 1.0)
        shifted = crop_view(sm["cam"][k] + np.array([0, 0.06, 0]), arrays.crop224_from_crop, SIZE)
        off = renderer.overlay(crop, vertices, sm["tex"][k], sm["light"][k], shifted, 1.0)
    diff_same = np.abs(same.astype(int) - crop).mean()
    diff_off = np.abs(off.astype(int) - crop).mean()
    assert diff_same < 4.0 and diff_off > 3 * diff_same


def test_projection_agrees_with_the_renderers_view(clip, model):
    arrays = load_clip(clip)
    points = model_landmarks(model.head, arrays.smoothed)
    ours = project(points, arrays.smoothed["cam"], arrays.crop224_from_crop)
    for k in (0, 5):
        view = crop_view(arrays.smoothed["cam"][k], arrays.crop224_from_crop, SIZE)
        np.testing.assert_allclose(view.project(points[k]), ours[k], atol=1e-9)


def test_render_clip_writes_panels_sheet_plot_and_record(clip, model, tmp_path):
    out = tmp_path / "render"
    record = render_clip(clip, model, FAST, out)
    assert json.loads(json.dumps(record)) == record  # JSON-able as it is
    assert record["flags"] == [] and record["suspicion"] < 1
    assert len(record["even_frames"]) == 3 and len(record["worst_frames"]) == 2
    assert set(record["files"]) >= {"sheet.png", "trajectory.png", "qa.json"}
    for name in record["files"]:
        assert (out / name).is_file(), name
    panel = oiio.ImageBuf(str(out / record["sampled"][0]["image"]))
    assert (panel.spec().width, panel.spec().height) == (3 * SIZE, SIZE)
    pixels = panel.get_pixels(oiio.UINT8)
    detail = pixels[:, 2 * SIZE:]
    assert detail[SIZE // 2, SIZE // 2].mean() > 40 and detail[2, 2].max() == 0  # a lit grey head on black
    sheet = oiio.ImageBuf(str(out / "sheet.png"))
    assert sheet.spec().width > 2 * 3 * 64
    assert json.loads((out / "qa.json").read_text()) == record
    assert record["metrics"]["jitter_raw"] > record["metrics"]["jitter_smoothed"]


def test_flags_of_other_stages_are_written_on_the_sheet(clip, model, tmp_path):
    """The sync and encoder-agreement flags (raised by the mesh and agree stages) appear in the
    sheet's header beside the QA flags: the header differs, the frames below it do not."""
    plain = render_clip(clip, model, FAST, tmp_path / "plain")
    flagged = render_clip(clip, model, FAST, tmp_path / "flagged", other_flags=("av_sync_low",))
    a = oiio.ImageBuf(str(tmp_path / "plain" / plain["sheet"])).get_pixels(oiio.UINT8)
    b = oiio.ImageBuf(str(tmp_path / "flagged" / flagged["sheet"])).get_pixels(oiio.UINT8)
    assert b.shape[0] >= a.shape[0] and b.shape[1:] == a.shape[1:]  # the header may wrap onto a new line
    frames = a.shape[0] - 80  # the tiles below the header, aligned at the bottom
    np.testing.assert_array_equal(a[-frames:], b[-frames:])
    assert (a[:40] != b[:40]).any()
    assert flagged["flags"] == plain["flags"]  # the record's flags are the stage's to merge


def test_jpeg_sheet_and_full_video_with_audio(clip, model, tmp_path):
    config = replace(FAST, image_format="jpeg", full_video=True, frame_images=False, keep_displacement=True)
    record = render_clip(clip, model, config, tmp_path)
    assert record["sheet"] == "sheet.jpg" and oiio.ImageInput.open(str(tmp_path / "sheet.jpg")).format_name() == "jpeg"
    assert any(f.endswith("_displacement.exr") for f in record["files"])
    with av.open(str(tmp_path / "overlay.mp4")) as container:
        video, audio = container.streams.video[0], container.streams.audio[0]
        assert video.codec_context.name == "h264" and (video.width, video.height) == (2 * SIZE, SIZE)
        assert audio.codec_context.name == "aac" and audio.rate == 16000
        assert sum(1 for _ in container.decode(video)) == 10


def test_nan_coefficients_fail_the_clip_naming_file_and_frame(clip, model, tmp_path):
    with np.load(clip.smoothed) as z:
        exp = z["exp"].copy()
    exp[7, 3] = np.nan
    bad = copy_clip(clip, tmp_path / "in", exp=exp)
    with pytest.raises(ClipInputError) as e:
        render_clip(bad, model, FAST, tmp_path / "out")
    assert e.value.reason == "non_finite" and str(bad.smoothed) in str(e.value) and "exp" in str(e.value)
    assert "frame 7" in str(e.value)


def test_a_missing_crop_fails_the_clip_naming_it(clip, model, tmp_path):
    missing = replace(clip, crop_video=tmp_path / "gone" / "crop.mp4")
    with pytest.raises(ClipInputError) as e:
        render_clip(missing, model, FAST, tmp_path / "out")
    assert e.value.reason == "missing_input" and str(missing.crop_video) in str(e.value)


def test_arrays_that_disagree_on_frames_fail(clip, model, tmp_path):
    with np.load(clip.smoothed) as z:
        short = z["pose"][:-2]
    with pytest.raises(ClipInputError, match="pose has 8 frames"):
        load_clip(copy_clip(clip, tmp_path, pose=short))


def test_choose_frames_spreads_evenly_and_adds_distinct_worst_frames():
    badness = np.zeros(60)
    badness[[20, 21, 22, 45]] = [5, 6, 5, 3]
    even, worst = choose_frames(badness, 4, 3, min_gap=5)
    assert even == [0, 20, 39, 59]
    # 21 is the worst; 20 is already shown, 22 is too near 21; then 45; then the first of the rest.
    assert worst == [1, 21, 45]


def test_flags_and_suspicion_follow_the_thresholds():
    thresholds = FlagThresholds()
    metrics = {"landmark_error": thresholds.landmark_error / 2, "face_size_px": thresholds.face_size_px / 2,
               "detection_score": None, "jitter": 0.0}
    raised, ratios, suspicion = flags(metrics, thresholds)
    assert raised == ["face_size_px"] and ratios["face_size_px"] == 2.0 and suspicion == 2.0
    assert "detection_score" not in ratios  # a metric that could not be had raises nothing


def test_bridged_frames_are_gaps_longer_than_the_detector_stride():
    detected = np.zeros(31, dtype=bool)
    detected[[0, 5, 10, 25, 30]] = True  # stride 5; the detector missed at 15 and 20
    bridged = bridged_frames(detected)
    assert np.flatnonzero(bridged).tolist() == list(range(11, 25))


def test_subdivision_keeps_the_surface_and_quadruples_faces(model):
    head = model.head
    sub = Subdivision.of(head, 2)
    assert len(sub.faces) == 16 * len(head.faces)
    fine = sub.apply(head.template)
    np.testing.assert_allclose(fine[:head.n_vertices], head.template)
    a, b = head.faces[0, 0], head.faces[0, 1]
    midpoint = (head.template[a] + head.template[b]) / 2
    assert np.min(np.linalg.norm(fine - midpoint, axis=1)) < 1e-12
    assert sub.uv.shape == (len(fine), 2) and sub.uv.min() >= 0 and sub.uv.max() <= 1


# ---------------------------------------------------------------- decisions


def decision(clip: str, verdict: str, note: str = "") -> Decision:
    return Decision(clip=clip, verdict=verdict, note=note, time=now(), reviewer="test")


def test_last_decision_wins_and_export_lists(tmp_path):
    log = tmp_path / "qa" / "decisions.jsonl"
    append_decision(log, decision("a", "reject", "jaw lags"))
    append_decision(log, decision("a", "accept"))
    append_decision(log, decision("b", "reject", 'a "quoted" <note>'))
    loaded = load_decisions(log)
    assert loaded["a"].verdict == "accept" and loaded["b"].note == 'a "quoted" <note>'
    assert export(loaded, ["a", "b", "c"]) == {"accepted": ["a"], "rejected": ["b"], "unreviewed": ["c"]}


def test_a_half_written_last_line_is_skipped_with_a_warning(tmp_path):
    log = tmp_path / "decisions.jsonl"
    append_decision(log, decision("a", "reject"))
    with open(log, "ab") as f:
        f.write(b'{"clip": "b", "verdict": "acc')  # a crash mid-write
    with pytest.warns(DecisionLogWarning, match=r"decisions.jsonl:2: .*cut short"):
        loaded = load_decisions(log)
    assert list(loaded) == ["a"]
    append_decision(log, decision("c", "accept"))  # lands on its own line, after the fragment
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DecisionLogWarning)
        assert sorted(load_decisions(log)) == ["a", "c"]


@pytest.mark.parametrize("kind", ["folder", "link"])
def test_a_decision_log_that_is_no_plain_file_is_an_error_not_every_clip_unreviewed(tmp_path, kind):
    from vtfset.qa.decisions import DecisionLogError

    log = tmp_path / "qa" / "decisions.jsonl"
    log.parent.mkdir()
    outside = tmp_path / "elsewhere.jsonl"
    outside.write_bytes(b"")
    if kind == "folder":
        log.mkdir()
    else:
        log.symlink_to(outside)
    with pytest.raises(DecisionLogError, match="symbolic link" if kind == "link" else "not a plain file"):
        load_decisions(log)
    with pytest.raises(DecisionLogError):
        append_decision(log, decision("a", "reject"))
    assert outside.read_bytes() == b"", "nothing is written through the link"


def test_bad_decisions_are_refused(tmp_path):
    log = tmp_path / "decisions.jsonl"
    with pytest.raises(DecisionError, match="verdict"):
        append_decision(log, decision("a", "maybe"))
    with pytest.raises(DecisionError, match="not a clip"):
        append_decision(log, decision("zzz", "accept"), known_clips=["a"])
    assert not log.exists()


def test_concurrent_appends_keep_every_line_whole(tmp_path):
    log = tmp_path / "decisions.jsonl"
    note = "x" * 3000  # longer than a pipe buffer's atomic size; one O_APPEND write keeps it whole

    def write(worker: int) -> None:
        for i in range(20):
            append_decision(log, decision(f"c{worker}-{i}", "accept", note[:2000]))

    threads = [threading.Thread(target=write, args=(w,)) for w in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lines = log.read_bytes().splitlines()
    assert len(lines) == 80 and all(json.loads(line)["note"] == note[:2000] for line in lines)
    assert len(load_decisions(log)) == 80
    assert os.stat(log).st_size == sum(len(line) + 1 for line in lines)


def test_write_export_writes_the_three_lists_with_counts(tmp_path):
    from vtfset.qa import write_export

    lists = export({"a": decision("a", "reject")}, ["a", "b"])
    path = write_export(tmp_path / "qa" / "export.json", lists)
    assert json.loads(path.read_text()) == {"accepted": [], "rejected": ["a"], "unreviewed": ["b"],
                                            "counts": {"accepted": 0, "rejected": 1, "unreviewed": 1}}


def test_sparse_normals_match_the_renderers(model):
    from vtfset.heads.render import vertex_normals
    from vtfset.qa.panels import Normals

    head = model.head
    vertices = head.template + np.random.default_rng(3).normal(0, 1e-3, head.template.shape)
    np.testing.assert_allclose(Normals(head.faces, head.n_vertices)(vertices), vertex_normals(vertices, head.faces),
                               atol=1e-12)


def test_a_head_without_uv_landmarks_or_albedo_still_renders(clip, model, tmp_path):
    """As a deca pack's FLAME loads: no UV map (no detail), no albedo model, here no landmarks either."""
    bare = RenderModel(replace(model.head, uv=None, landmarks5=None), None, model.detail_decoder, "deca")
    record = render_clip(clip, bare, FAST, tmp_path)
    assert record["metrics"]["landmark_error"] is None and "landmark_error" not in record["ratios"]
    assert "no UV map" in record["detail"] and (tmp_path / "sheet.png").is_file()
    # Nothing measured a frame's badness: no frame is called worst, and the record says what is missing.
    assert record["worst_frames"] == [] and record["worst_by"] is None
    assert not any(entry["worst"] for entry in record["sampled"])
    assert {"landmark_error", "bad_frame_share", "jitter"} <= set(record["unmeasured"])
    assert "--landmarks" in record["unmeasured"]["landmark_error"]


def test_without_landmarks_the_fit_residual_picks_the_worst_frames(clip, model, tmp_path):
    bare = RenderModel(replace(model.head, landmarks5=None), None, model.detail_decoder, "deca")
    n = len(load_clip(clip))
    residual = np.full(n, 2.0, np.float32)
    residual[n // 3] = 40.0  # one frame the fit could not follow
    residual[0] = -1.0  # one Face Mesh did not measure
    record = render_clip(clip, bare, FAST, tmp_path, residual_px=residual)
    assert record["worst_by"] == "fit residual" and n // 3 in record["worst_frames"]
    assert 0 not in record["worst_frames"]


def test_track_arrays_give_detection_score_and_bridged_share(clip, model, tmp_path):
    n = 10
    detected = np.zeros(n, dtype=bool)
    detected[[0, 2, 8]] = True  # stride 2; the detector missed at 4 and 6
    np.savez(tmp_path / "tracks.npz", t0_frames=np.arange(-2, n + 2, dtype=np.int32),
             t0_scores=np.full(n + 4, 0.5, np.float32), t0_detected=np.concatenate([[True, False], detected, [False, True]]))
    files = replace(clip, tracks=tmp_path / "tracks.npz", track=0)
    metrics = clip_metrics(load_clip(files), model.head, SIZE, FlagThresholds())["clip"]
    assert metrics["detection_score"] == pytest.approx(0.5) and metrics["interpolated_share"] == pytest.approx(0.5)
    raised, _, _ = flags(metrics, FlagThresholds())
    assert {"detection_score", "interpolated_share"} <= set(raised)
    with pytest.raises(ClipInputError, match="no t1_frames"):
        load_clip(replace(files, track=1))


def test_coefficients_of_the_first_encode_version_still_load(clip, tmp_path):
    """Encode stage version 1 named the 224 <- crop transform crop224_from_crop512."""
    old = copy_clip(clip, tmp_path)
    with np.load(old.raw) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["crop224_from_crop512"] = arrays.pop("crop224_from_crop")
    np.savez(old.raw, **arrays)
    np.testing.assert_array_equal(load_clip(old).crop224_from_crop, load_clip(clip).crop224_from_crop)
    del arrays["crop224_from_crop512"]
    np.savez(old.raw, **arrays)
    with pytest.raises(ClipInputError, match="crop224_from_crop or crop224_from_crop512"):
        load_clip(old)


def test_unmeasurable_metrics_flag_as_worst_and_stay_json():
    raised, ratios, suspicion = flags({"landmark_error": float("nan"), "face_size_px": 0.0}, FlagThresholds())
    assert raised == ["face_size_px", "landmark_error"] and suspicion == 1e6
    json.dumps(ratios, allow_nan=False)


def test_a_near_perfect_detection_score_is_not_suspicious():
    thresholds = FlagThresholds()
    _, ratios, _ = flags({"detection_score": 0.999}, thresholds)
    assert ratios["detection_score"] < 0.01
    raised, ratios, _ = flags({"detection_score": thresholds.detection_score - 0.05}, thresholds)
    assert raised == ["detection_score"] and ratios["detection_score"] > 1
