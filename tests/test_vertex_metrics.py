"""The vertex-space metrics (vtfset/trainer/vertex_metrics.py) against values worked out by hand on
a tiny mesh, and on the stand-in head where a known jaw opening gives a known error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vtfset.heads import regions as regions_of
from vtfset.trainer import vertex_metrics as vm


def test_lengths_are_numpys_norms_to_the_bit():
    xyz = np.random.default_rng(2).normal(0, 5, (7, 11, 3))
    np.testing.assert_array_equal(vm.lengths(xyz), np.linalg.norm(xyz, axis=-1))
    assert vm.lengths(np.array([3.0, 4.0, 12.0])) == 13.0


def test_lip_vertex_error_is_the_largest_lip_distance_per_frame():
    real = np.zeros((2, 4, 3))
    predicted = real.copy()
    predicted[0, 0] = [3, 4, 0]  # 5 away: a lip vertex
    predicted[0, 1] = [0, 0, 1]  # 1 away: a lip vertex, not the largest
    predicted[1, 3] = [9, 0, 0]  # 9 away, but not a lip vertex
    predicted[1, 2] = [0, 2, 0]
    per_frame = vm.lip_vertex_error(predicted, real, np.array([0, 1, 2]))
    assert per_frame.tolist() == [5.0, 2.0]  # LVE = their mean, 3.5


def test_upper_face_dynamics_deviation_compares_each_vertex_spread_over_time():
    template = np.zeros((2, 3))
    real = np.zeros((3, 2, 3))
    real[:, 0, 0] = [0, 1, 2]  # distances 0, 1, 2: std sqrt(2/3)
    predicted = np.zeros((3, 2, 3))
    predicted[:, 0, 0] = [1, 1, 1]  # still (std 0), away from the template
    predicted[:, 1, 1] = [0, 0, 3]  # distances 0, 0, 3: std sqrt(2)
    fdd = vm.upper_face_dynamics_deviation(predicted, real, template, np.array([0, 1]))
    assert fdd == pytest.approx((math.sqrt(2 / 3) + math.sqrt(2)) / 2)


def test_mouth_opening_difference_uses_the_inner_lips_midpoints():
    regions = regions_of.FaceRegions(lips=np.array([0, 1, 2, 3]), upper_face=np.array([], int),
                             upper_lip=np.array([0, 1]), lower_lip=np.array([2, 3]))
    vertices = np.zeros((1, 4, 3))
    vertices[0, :2, 1] = [1.0, 3.0]  # upper lip's mean y 2
    vertices[0, 2:, 1] = [-1.0, -1.0]  # lower lip's -1: opening 3
    assert vm.mouth_opening(vertices, regions).tolist() == [3.0]


def test_beat_alignment_scores_each_head_beat_by_its_nearest_audio_beat():
    assert vm.beat_alignment(np.array([10, 20]), np.array([10, 23])) == pytest.approx((1 + math.exp(-9 / 18)) / 2)
    assert vm.beat_alignment(np.array([], int), np.array([5])) is None
    # Kinematic beats: where the head's angular speed has a local minimum (a nod's ends).
    t = np.arange(60)
    pose = np.zeros((60, 6))
    pose[:, 0] = 0.2 * np.sin(2 * np.pi * t / 20)  # a nod every 20 frames: speed minima at its turns
    beats = vm.head_beats(pose)
    assert set(np.round(beats % 10)) <= {4, 5, 6}, beats  # the sine's extremes, frames 5, 15, 25, ...
    # Audio beats: onsets, peaks of the positive spectral flux.
    mel = np.zeros((60, 4))
    mel[[10, 30, 50]] = 5.0
    assert vm.audio_beats(mel).tolist() == [10, 30, 50]


def test_on_the_stand_in_a_wrong_jaw_opening_is_millimetres_of_lip_error():
    from vtfset.heads.standin import load_standin

    standin = load_standin()
    regions = regions_of.standin_regions(standin.head, standin.vertex_part)
    assert len(regions.lips) > 20 and len(regions.upper_face) > 50
    metrics = vm.VertexMetrics(standin.head, regions)
    real = np.zeros((4, 184))
    real[:, 3] = 0.2  # the jaw open 0.2 rad (11.5 degrees) throughout
    report = metrics([np.zeros((4, 184))], [real], [np.zeros((4, 8))])
    closed, opened = metrics.pose(np.zeros((1, 184))), metrics.pose(real[:1])
    posed = metrics.posed_regions  # pose() gives the regions' vertices only
    assert report["mod_mm"] == pytest.approx(float(vm.mouth_opening(opened, posed)[0] - vm.mouth_opening(closed, posed)[0]))
    full = standin.head.vertices(np.zeros((1, 100)), np.zeros((1, 50)), np.array([[0, 0, 0, 0.2, 0, 0]]))
    np.testing.assert_allclose(opened[0, posed.lips], full[0, regions.lips] * 1000, atol=1e-9)  # as the whole mesh poses them
    assert 10 < report["mod_mm"] < 30 and report["lve_mm"] >= report["mod_mm"] / 2
    assert report["fdd_mm"] == pytest.approx(0.0, abs=1e-9)  # the jaw moves no upper-face vertex
    assert metrics([real], [real], [np.zeros((4, 8))])["lve_mm"] == 0.0


def flame_pack(folder, rng_seed: int = 0):
    """A deca-kind pack whose head is a synthetic FLAME (random arrays in FLAME's layout) with a
    DECA-layout landmark file, and FLAME_masks.pkl-like region masks beside it: (pack, masks file, masks)."""
    import pickle

    from test_flame_loader import flame_arrays, write_flame, write_landmark_embedding
    from vtfset.packs import write_pack

    rng = np.random.default_rng(rng_seed)
    folder.mkdir(parents=True)
    write_flame(folder / "generic_model.pkl", flame_arrays(rng))
    write_landmark_embedding(folder / "landmark_embedding.npy", rng)
    write_pack(folder, "deca", "deca-test", "1", {"head": "generic_model.pkl", "landmarks": "landmark_embedding.npy"})
    vertices = rng.permutation(5023)
    masks = {"lips": vertices[:40], "forehead": vertices[40:100], "eye_region": vertices[90:150],
             "nose": vertices[150:200], "face": vertices[:1000]}
    (folder.parent / "FLAME_masks.pkl").write_bytes(pickle.dumps(masks, protocol=2))  # FLAME's are protocol 2
    return folder, folder.parent / "FLAME_masks.pkl", masks


def test_flame_regions_are_flame_masks_lips_and_upper_face(tmp_path):
    from vtfset.packs import load_pack
    from vtfset.packs import pack_head
    from vtfset.heads.layout import JAW_ROTATION

    pack, masks_file, masks = flame_pack(tmp_path / "pack")
    head = pack_head(load_pack(str(pack), need=("head",)))
    regions = regions_of.flame_regions(head, regions_of.read_flame_masks(masks_file), masks_file)
    np.testing.assert_array_equal(regions.lips, np.sort(masks["lips"]))
    np.testing.assert_array_equal(regions.upper_face, np.union1d(masks["forehead"], masks["eye_region"]))  # no nose
    # The inner lips' midpoints: the three lip vertices nearest iBUG points 62 and 66 with the jaw open.
    pose = np.zeros((1, 6))
    pose[0, JAW_ROTATION.start] = regions_of.OPEN_JAW_RAD
    opened = head.vertices(np.zeros((1, 100)), np.zeros((1, 50)), pose)[0]
    point_62 = head.landmarks68.locate(opened[None])[0][62]
    lips = np.sort(masks["lips"])
    nearest = lips[np.argsort(np.linalg.norm(opened[lips] - point_62, axis=1))[:3]]
    assert sorted(regions.upper_lip.tolist()) == sorted(nearest.tolist())
    assert set(regions.lower_lip.tolist()) <= set(lips.tolist())


def test_damaged_or_hostile_region_masks_are_one_line_naming_the_file(tmp_path):
    import pickle

    from vtfset.packs import load_pack
    from vtfset.packs import pack_head
    from vtfset.heads import UnsafePickleError

    pack, masks_file, masks = flame_pack(tmp_path / "pack")
    head = pack_head(load_pack(str(pack), need=("head",)))
    bad = tmp_path / "bad.pkl"
    for content, message in (({k: v for k, v in masks.items() if k != "lips"}, "region 'lips' is missing"),
                             ({**masks, "forehead": np.array([0, 6000])}, "region 'forehead' is not a list of vertex indices"),
                             ([1, 2], "expected a pickled dict")):
        bad.write_bytes(pickle.dumps(content, protocol=2))
        with pytest.raises(regions_of.RegionError, match=message) as caught:
            regions_of.flame_regions(head, regions_of.read_flame_masks(bad), bad)
        assert str(bad) in str(caught.value)
    bad.write_bytes(pickle.dumps(__import__("os").getcwd))  # a pickle naming code: refused, never run
    with pytest.raises(UnsafePickleError):
        regions_of.read_flame_masks(bad)
    bad.write_bytes(b"\x80\x02not a pickle")
    with pytest.raises(regions_of.RegionError, match="not a readable FLAME_masks.pkl"):
        regions_of.read_flame_masks(bad)
