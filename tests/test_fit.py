"""The fit: the landmark rig, the Face Mesh embedding (files and derivation), and the clip fit
recovering known motion from landmarks rendered through the same camera the pipeline uses."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vtfset.packs import EmbeddingError, load_pack, pack_head, read_embedding, write_embedding
from vtfset.fit import FitConfig, fit_clip
from vtfset.fit.embedding import DeriveConfig, derive_embedding
from vtfset.packs.embedding import with_ids
from vtfset.fit.rig import LandmarkRig
from vtfset.fit.solve import ENCODER_SIZE, _pixels_from_encoder
from vtfset.geometry import rescale_transform
from vtfset.heads import load_standin
from vtfset.heads.model import LandmarkEmbedding
from vtfset.pose import geodesic_degrees

CROP = 512
N_FRAMES = 40


@pytest.fixture(scope="module")
def head():
    return pack_head(load_pack("standin"))


def _truth(n: int = N_FRAMES, seed: int = 0) -> dict[str, np.ndarray]:
    """A smooth clip: the head turning and nodding, the jaw opening and closing, a few expressions."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    angles = np.stack([6 * np.sin(2 * np.pi * 0.4 * t), 15 * np.sin(2 * np.pi * 0.25 * t + 1), 3 * np.sin(t)], 1)
    jaw = np.zeros((n, 3))
    jaw[:, 0] = np.deg2rad(6 + 6 * np.sin(2 * np.pi * 1.5 * t))
    exp = np.zeros((n, 50))
    exp[:, :4] = 0.8 * np.sin(2 * np.pi * 0.7 * t[:, None] + rng.uniform(0, 6, 4))
    cam = np.stack([np.full(n, 7.5), 0.004 * np.sin(t), -0.02 + 0.003 * np.cos(t)], 1)
    pose = np.concatenate([Rotation.from_euler("xyz", angles, degrees=True).as_rotvec(), jaw], 1)
    return {"shape": np.zeros((n, 100)), "tex": np.zeros((n, 50)), "exp": exp, "pose": pose, "cam": cam,
            "light": np.zeros((n, 27)), "detail": np.zeros((n, 128))}


def _observe(head, truth: dict[str, np.ndarray]) -> np.ndarray:
    """Face Mesh-like points: the embedded landmarks projected into the 512 crop, OpenCV pixel
    coordinates, through the encoder's 224 <- 512 transform (as a real clip's are)."""
    landmarks = head.landmarks_mesh.locate(head.vertices(truth["shape"], truth["exp"], truth["pose"]))
    cam = truth["cam"]
    xy = cam[:, None, :1] * (landmarks[..., :2] + cam[:, None, 1:])
    pixels224 = (np.stack([xy[..., 0], -xy[..., 1]], -1) + 1) * ENCODER_SIZE / 2
    a, b = _pixels_from_encoder(rescale_transform(CROP))
    points = np.zeros(landmarks.shape)
    points[..., :2] = pixels224 @ a.T + b - 0.5
    return points


def _start(truth: dict[str, np.ndarray], seed: int = 1) -> dict[str, np.ndarray]:
    """An encoder's guess: the truth with a constant rotation offset, a jaw too closed, expression noise."""
    rng = np.random.default_rng(seed)
    start = {k: v.astype(np.float32) for k, v in truth.items()}
    offset = Rotation.from_euler("xyz", [3, -4, 2], degrees=True)
    start["pose"][:, :3] = (offset * Rotation.from_rotvec(truth["pose"][:, :3])).as_rotvec()
    start["pose"][:, 3] = truth["pose"][:, 3] * 0.4
    start["exp"] = (truth["exp"] + rng.normal(0, 0.3, truth["exp"].shape)).astype(np.float32)
    start["cam"][:, 0] *= 1.05
    return start


def _fit(head, start, points, measured, **changes):
    config = dataclasses.replace(FitConfig(), **{"iterations": 40, **changes})
    return fit_clip(head, head.landmarks_mesh, start, points, measured, rescale_transform(CROP), config)


def test_rig_gives_the_whole_meshs_landmarks(head):
    rng = np.random.default_rng(3)
    shape, exp, pose = rng.normal(0, 1, 100), rng.normal(0, 1, (3, 50)), rng.normal(0, 0.2, (3, 6))
    whole = head.landmarks_mesh.locate(head.vertices(np.tile(shape, (3, 1)), exp, pose))
    rig = LandmarkRig(head, head.landmarks_mesh, shape)
    assert np.allclose(rig.landmarks(torch.tensor(exp), torch.tensor(pose)).numpy(), whole, atol=1e-12)


@pytest.mark.slow  # renders and fits many frames
def test_fit_recovers_known_motion_from_rendered_landmarks(head):
    truth = _truth()
    start = _start(truth)
    outcome = _fit(head, start, _observe(head, truth), np.ones(N_FRAMES, bool))
    fitted = outcome.coefficients
    before = geodesic_degrees(start["pose"][:, :3], truth["pose"][:, :3])
    after = geodesic_degrees(fitted["pose"][:, :3], truth["pose"][:, :3])
    jaw_before = geodesic_degrees(start["pose"][:, 3:], truth["pose"][:, 3:])
    jaw_after = geodesic_degrees(fitted["pose"][:, 3:], truth["pose"][:, 3:])
    assert np.median(before) > 4 and np.median(after) < 0.5, (np.median(before), np.median(after))
    assert np.median(jaw_before) > 2 and np.median(jaw_after) < 0.5, (np.median(jaw_before), np.median(jaw_after))
    # Expression is the least observable part (docs/fit.md): it must not get worse.
    assert np.abs(fitted["exp"] - truth["exp"]).mean() <= np.abs(start["exp"] - truth["exp"]).mean()
    assert outcome.figures["residual_px"]["median"] < 1.0 < outcome.figures["residual_px"]["start_median"]
    assert not outcome.figures["diverged"]
    # What the fit does not solve for is the encoder's, untouched.
    for key in ("tex", "light", "detail"):
        assert np.array_equal(fitted[key], start[key])


@pytest.mark.slow  # renders and fits many frames
def test_frames_the_mesh_did_not_measure_are_carried_by_their_neighbours(head):
    truth = _truth()
    points = _observe(head, truth)
    measured = np.ones(N_FRAMES, bool)
    measured[18:23] = False
    points[18:23] = np.random.default_rng(0).uniform(0, CROP, points[18:23].shape)  # what a lost mesh gives
    outcome = _fit(head, _start(truth), points, measured)
    gap = geodesic_degrees(outcome.coefficients["pose"][18:23, :3], truth["pose"][18:23, :3])
    assert gap.max() < 1.5, gap
    assert np.isnan(outcome.residual_px[18:23]).all() and np.isfinite(outcome.residual_px[measured]).all()
    assert outcome.figures["measured_frames"] == N_FRAMES - 5


@pytest.mark.slow  # renders and fits many frames
def test_a_clip_the_face_model_cannot_explain_is_flagged_and_keeps_the_encoders_values(head):
    truth = _truth()
    start = _start(truth)
    noise = np.random.default_rng(5).uniform(0, CROP, (N_FRAMES, 468, 3))  # no face at all
    outcome = _fit(head, start, noise, np.ones(N_FRAMES, bool))
    assert outcome.figures["diverged"]
    assert np.array_equal(outcome.coefficients["pose"], start["pose"])
    assert np.array_equal(outcome.coefficients["exp"], start["exp"])


def test_fit_is_deterministic(head):
    truth = _truth(n=20)
    start, points = _start(truth), _observe(head, truth)
    a = _fit(head, start, points, np.ones(20, bool), iterations=10)
    b = _fit(head, start, points, np.ones(20, bool), iterations=10)
    for key in a.coefficients:
        assert a.coefficients[key].tobytes() == b.coefficients[key].tobytes(), key
    assert a.residual_px.tobytes() == b.residual_px.tobytes()


@pytest.mark.slow  # renders and fits many frames
def test_a_flame_layout_head_fits_with_the_same_code(tmp_path):
    """The tests' generated FLAME-format model (random arrays, pose correctives included), given a
    published-format embedding file, through the loader the packs use."""
    from test_flame_loader import flame_arrays, write_flame
    from vtfset.heads import load_flame

    rng = np.random.default_rng(0)
    arrays = flame_arrays(rng)
    write_flame(tmp_path / "generic_model.pkl", arrays)
    flame = load_flame(tmp_path / "generic_model.pkl")
    ids = np.arange(0, 468, 4)
    faces = rng.integers(0, len(flame.faces), len(ids))
    bary = rng.dirichlet(np.ones(3), len(ids))
    np.savez(tmp_path / "mediapipe_landmark_embedding.npz", lmk_face_idx=faces, lmk_b_coords=bary,
             landmark_indices=ids)
    embedding = read_embedding(tmp_path / "mediapipe_landmark_embedding.npz", flame.faces)
    flame = dataclasses.replace(flame, landmarks_mesh=embedding)
    truth = _truth(n=12)
    truth["cam"][:, 0] = 2.0  # the random head is 0.2 wide: fill the crop
    truth["cam"][:, 1:] = 0.0
    points = np.zeros((12, 468, 3))
    points[:, ids] = _observe(flame, truth)
    start = _start(truth)
    outcome = _fit(flame, start, points, np.ones(12, bool))
    assert outcome.figures["residual_px"]["median"] < outcome.figures["residual_px"]["start_median"] / 3
    assert np.median(geodesic_degrees(outcome.coefficients["pose"][:, :3], truth["pose"][:, :3])) < 1.0


def test_embedding_files_round_trip_and_bad_ones_name_the_problem(tmp_path, head):
    faces = head.faces
    rng = np.random.default_rng(1)
    face_index, bary, ids = rng.integers(0, len(faces), 120), rng.dirichlet(np.ones(3), 120), np.arange(120) * 3
    write_embedding(tmp_path / "e.npz", face_index, bary, ids, {"note": "test"})
    first = (tmp_path / "e.npz").read_bytes()
    write_embedding(tmp_path / "e.npz", face_index, bary, ids, {"note": "test"})
    assert (tmp_path / "e.npz").read_bytes() == first  # byte-reproducible
    embedding = read_embedding(tmp_path / "e.npz", faces)
    expected = with_ids(LandmarkEmbedding.on_faces(faces, face_index, bary), ids)
    assert np.array_equal(embedding.vertex_index, expected.vertex_index)
    assert np.allclose(embedding.weights, expected.weights) and np.array_equal(embedding.point_ids, ids)

    np.savez(tmp_path / "other.npz", something=np.zeros(3))
    with pytest.raises(EmbeddingError, match=r"other\.npz: expected arrays point_ids"):
        read_embedding(tmp_path / "other.npz", faces)
    np.savez(tmp_path / "range.npz", lmk_face_idx=face_index, lmk_b_coords=bary, landmark_indices=ids + 500)
    with pytest.raises(EmbeddingError, match=r"range\.npz: point ids must be distinct Face Mesh numbers"):
        read_embedding(tmp_path / "range.npz", faces)
    np.savez(tmp_path / "faces.npz", lmk_face_idx=face_index + len(faces), lmk_b_coords=bary, landmark_indices=ids)
    with pytest.raises(EmbeddingError, match=r"faces\.npz: .*face indices"):
        read_embedding(tmp_path / "faces.npz", faces)


@pytest.mark.slow  # renders and fits many frames
def test_derivation_is_reproducible_and_lands_every_point_on_the_head():
    standin = load_standin()
    albedo = standin.albedo.colours(np.zeros((1, 50)))[0]
    config = DeriveConfig(views=6, held_out=2)
    a, figures = derive_embedding(standin.head, albedo, config)
    b, _ = derive_embedding(standin.head, albedo, config)
    assert len(a) == 468 and np.array_equal(a.vertex_index, b.vertex_index) and np.array_equal(a.weights, b.weights)
    assert figures["usable_views"] >= 5 and figures["held_out_error_px"]["median"] < 20
    # Face Mesh's lip points sit lower on the head than its brow points.
    rest = a.locate(standin.head.template[None])[0]
    assert rest[13, 1] < rest[105, 1]


def test_the_shipped_embedding_is_the_packs_and_reprojects_well():
    pack = load_pack("standin")
    head = pack_head(pack)
    assert head.landmarks_mesh is not None and len(head.landmarks_mesh) == 468
    with np.load(pack.path("mesh_embedding")) as z:
        import json

        figures = json.loads(bytes(z["figures"]))
    assert figures["held_out_error_px"]["median"] < 10


def test_the_data_format_lists_every_shipped_array():
    from vtfset.stages import RECIPE

    doc = (Path(__file__).parent.parent / "docs" / "data-format.md").read_text()
    for stage in RECIPE:
        for ship in stage.ships:
            row = f"| `{ship.member}` | {ship.dtype} | {' x '.join(['N', *map(str, ship.trailing)])} | {stage.name} |"
            assert row in doc, f"docs/data-format.md lacks the row of {ship.member}: {row}"


def test_a_recipe_picks_its_stages_and_a_list_the_registry_cannot_run_is_refused(tmp_path, capsys):
    from vtfset.cli import main
    from vtfset.config import ConfigError
    from vtfset.recipe import parse_config, select

    names = ["probe", "track", "crop", "encode"]
    assert [s.name for s in select(parse_config({"stages": names}))] == names
    assert len(select(parse_config({}))) == 14
    with pytest.raises(ConfigError, match="'fit' reads 'mesh', which the list lacks: add 'mesh' or drop 'fit'"):
        select(parse_config({"stages": names + ["fit"]}))
    with pytest.raises(ConfigError, match="unknown stage 'fitt'"):
        select(parse_config({"stages": ["probe", "fitt"]}))
    with pytest.raises(ConfigError, match="'probe' is listed twice"):
        select(parse_config({"stages": ["probe", "probe"]}))
    with pytest.raises(ConfigError, match=r"fit\.iteration: unknown key"):
        parse_config({"fit": {"iteration": 3}})
    # From the command line: one line, exit 2, before the workspace is touched.
    (tmp_path / "r.toml").write_text('stages = ["probe", "agree"]\n')
    (tmp_path / "m.csv").write_text("video_id,path,subject_id\nv,v.mp4,s\n")
    assert main(["run", "--pipeline", str(tmp_path / "r.toml"), "--manifest", str(tmp_path / "m.csv"),
                 "--workdir", str(tmp_path / "w")]) == 2
    assert "stages: 'agree' reads 'mesh', which the list lacks" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_a_pack_without_an_embedding_is_refused_up_front_naming_the_command(tmp_path):
    import shutil

    from vtfset.recipe import parse_config
    from vtfset.packs import write_pack
    from vtfset.runner import ConfigView, StageRefused
    from vtfset.stages import fit

    source = load_pack("standin")
    files = {role: path.name for role, (path, _) in source.files.items() if role != "mesh_embedding"}
    for name in files.values():
        shutil.copy(source.root / name, tmp_path / name)
    write_pack(tmp_path, "standin", "no-embedding", "0", files)
    config = parse_config({"encode": {"pack": str(tmp_path)}})
    with pytest.raises(StageRefused, match=r"has no files\.mesh_embedding .*vtfset models embed-mesh --pack"):
        fit.prepare(ConfigView(config, fit.STAGE.sections), tmp_path)
    off = parse_config({"encode": {"pack": str(tmp_path)}, "fit": {"enabled": False}})
    assert fit.prepare(ConfigView(off, fit.STAGE.sections), tmp_path) == {"enabled": False}


def test_embed_mesh_refuses_a_missing_pack_or_file_in_one_line(tmp_path, capsys):
    from vtfset.cli import main

    bundled = load_pack("standin").root
    before = {p.name: p.read_bytes() for p in bundled.iterdir() if p.is_file()}
    assert main(["models", "embed-mesh", "--pack", str(tmp_path / "nope")]) == 2
    assert "nope/pack.toml: no pack.toml" in capsys.readouterr().err
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert main(["models", "embed-mesh", "--pack", "standin", "--embedding", str(tmp_path / "bad.npz"),
                 "--out", str(tmp_path / "copy")]) == 2
    assert "bad.npz: not an npz embedding file" in capsys.readouterr().err
    # The bundled pack lives inside the installed package: it gets no file of the user's, only a copy does.
    assert main(["models", "embed-mesh", "--pack", "standin", "--embedding", str(tmp_path / "bad.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --pack ") and "inside the installed vtfset package" in err
    assert {p.name: p.read_bytes() for p in bundled.iterdir() if p.is_file()} == before  # the pack is untouched


def test_a_measured_frame_with_no_finite_residual_ships_as_measured_and_bad():
    """A diverged fit whose fallback residual is not finite shipped -1, "not measured", on frames
    Face Mesh measured (issue 44): they ship as the crop's diagonal."""
    from vtfset.stages.fit import OFF_CROP_PX, UNMEASURED, stored_residual

    residual = np.array([2.0, np.inf, np.nan, np.nan])
    measured = np.array([True, True, True, False])
    assert stored_residual(residual, measured).tolist() == [2.0, np.float32(OFF_CROP_PX), np.float32(OFF_CROP_PX),
                                                            UNMEASURED]
