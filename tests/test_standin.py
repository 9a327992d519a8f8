"""The stand-in head and detail decoder: regenerated from their seeds, equal to the shipped assets."""

from __future__ import annotations

import numpy as np
import onnxruntime
import pytest

from vtfset.heads import HeadModel
from vtfset.heads.layout import JAW_ROTATION, N_EXPRESSION, N_POSE, N_SHAPE, Joint
from vtfset.heads.standin import EXPRESSION_NAMES, STANDIN_ASSET, Part, load_standin
from vtfset.heads.standin_build import V1_EXPRESSION, StandinConfig, generate_standin
from vtfset.heads.standin_detail import (
    DETAIL_DECODER_ASSET,
    DISPLACEMENT_LIMIT,
    N_INPUT,
    DetailDecoder,
    export_detail_decoder,
    sample_uv_map,
    vertex_uv,
)

MM = 1e-3


@pytest.fixture(scope="module")
def standin():
    return load_standin()


def rest(head: HeadModel, exp=None, jaw: float = 0.0) -> np.ndarray:
    pose = np.zeros((1, N_POSE))
    pose[0, JAW_ROTATION.start] = jaw
    e = np.zeros((1, N_EXPRESSION)) if exp is None else exp
    return head.vertices(np.zeros((1, N_SHAPE)), e, pose)[0]


def test_regenerating_from_the_seed_gives_the_shipped_asset_bit_for_bit():
    regenerated = generate_standin()
    with np.load(STANDIN_ASSET) as shipped:
        assert sorted(shipped.files) == sorted(regenerated)
        for key, array in regenerated.items():
            assert shipped[key].dtype == array.dtype, key
            assert np.array_equal(shipped[key], array), key


def test_another_seed_gives_another_identity_basis():
    other = generate_standin(StandinConfig(seed=7))
    with np.load(STANDIN_ASSET) as shipped:
        assert np.array_equal(shipped["template"], other["template"])  # the mean head is not random
        assert not np.array_equal(shipped["shape_basis"], other["shape_basis"])


def test_the_flame_scaled_expression_ranges_change_only_the_expression_basis_as_documented():
    v1 = generate_standin(StandinConfig(**V1_EXPRESSION))
    with np.load(STANDIN_ASSET) as shipped:
        assert all(np.array_equal(shipped[k], v1[k]) for k in shipped.files if k != "expression_basis")
        peak = np.linalg.norm(shipped["expression_basis"], axis=1).max(0)
    v1_peak = np.linalg.norm(v1["expression_basis"], axis=1).max(0)
    gains = dict(StandinConfig().expression_gains)
    for k, name in enumerate(EXPRESSION_NAMES):
        assert peak[k] == pytest.approx(v1_peak[k] * gains.get(name, 1.0), rel=2e-3), name
    # The random components' furthest vertex: 4 mm x (1 + j)^-0.3 at coefficient 1 (docs/models.md).
    j = np.arange(N_EXPRESSION - len(EXPRESSION_NAMES))
    tail = StandinConfig().expression_tail_peak_mm * MM * (1 + j) ** -0.3
    assert np.allclose(peak[len(EXPRESSION_NAMES):], tail, rtol=2e-3)
    assert peak.min() * 2 >= 2.5 * MM  # every component moves the skin by at least ~3 crop pixels at 2 sigma
    with pytest.raises(ValueError, match="not_a_movement"):
        generate_standin(StandinConfig(expression_gains=(("not_a_movement", 2.0),)))


def test_the_stand_in_is_a_head_model_in_flame_layout(standin):
    head = standin.head
    assert isinstance(head, HeadModel)
    assert head.n_vertices >= 2000
    assert head.shape_basis.shape == (head.n_vertices, 3, 100)
    assert head.expression_basis.shape == (head.n_vertices, 3, 50)
    assert len(head.landmarks68) == 68 and len(head.landmarks5) == 5
    assert head.uv is not None and head.uv.coords.min() >= 0 and head.uv.coords.max() <= 1
    np.testing.assert_allclose(head.skinning_weights.sum(1), 1.0, atol=1e-6)
    assert standin.albedo.basis.shape == (head.n_vertices, 3, 50)
    # Faces wind outwards: every face's normal points away from the centre of its part.
    vertices = rest(head)
    corners = vertices[head.faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    part = standin.vertex_part[head.faces[:, 0]]
    centres = np.array([[0.0, 0.0, -0.02]] + [vertices[standin.vertex_part == p].mean(0) for p in (1, 2, 3)])
    assert ((normals * (corners.mean(1) - centres[part])).sum(1) > 0).mean() > 0.99


def test_identity_basis_is_orthogonal_and_ordered(standin):
    flat = standin.head.shape_basis.reshape(-1, N_SHAPE).astype(np.float64)
    gram = flat.T @ flat
    norms = np.sqrt(np.diag(gram))
    assert np.all(np.diff(norms) < 0)  # spread decreases, like a PCA basis
    np.testing.assert_allclose(gram / np.outer(norms, norms), np.eye(N_SHAPE), atol=1e-3)


def test_landmarks_land_on_the_features(standin):
    head, part = standin.head, standin.vertex_part
    vertices = rest(head)
    left_eye, right_eye, nose, mouth_left, mouth_right = head.landmarks5.locate(vertices[None])[0]
    skin = vertices[part == Part.SKIN]
    # The nose tip is the most forward point region of the face.
    assert skin[:, 2].max() - nose[2] < 3 * MM
    # Eye centres lie in front of their eyeballs, within the eyeball's radius sideways and up.
    for landmark, eye in ((left_eye, Part.LEFT_EYE), (right_eye, Part.RIGHT_EYE)):
        centre = vertices[part == eye].mean(0)
        assert np.linalg.norm(landmark[:2] - centre[:2]) < StandinConfig().eye_radius
    assert left_eye[0] < 0 < right_eye[0]  # RetinaFace order: the image's left first (the subject's right)
    # Mouth corners sit at the lip line: beside the cut, at its height.
    lip_twins = np.flatnonzero((part == Part.SKIN) & (head.skinning_weights[:, Joint.JAW] == 1.0)
                               & np.isclose(vertices[:, 1], mouth_left[1], atol=3 * MM))
    assert lip_twins.size > 0
    assert mouth_left[0] < vertices[lip_twins, 0].min() <= vertices[lip_twins, 0].max() < mouth_right[0]
    assert nose[1] > mouth_left[1] and left_eye[1] > nose[1]


def test_jaw_opens_the_mouth_and_moves_only_the_lower_face(standin):
    head = standin.head
    closed, open_ = rest(head), rest(head, jaw=0.3)
    inner = head.landmarks68.locate(np.stack([closed, open_]))
    upper_lip, lower_lip = 62, 66
    assert np.linalg.norm(inner[0, upper_lip] - inner[0, lower_lip]) < 1 * MM  # lips meet at rest
    assert inner[1, upper_lip, 1] - inner[1, lower_lip, 1] > 10 * MM
    moved = np.linalg.norm(open_ - closed, axis=1) > 1e-6
    assert np.all(head.skinning_weights[moved, Joint.JAW] > 0)
    eyes = head.landmarks5.locate(np.stack([closed, open_]))[:, :2]
    np.testing.assert_allclose(eyes[0], eyes[1], atol=1e-9)


def test_expressions_are_local_to_the_face(standin):
    head, part = standin.head, standin.vertex_part
    displacement = np.linalg.norm(head.expression_basis, axis=1)  # V x 50
    assert np.all(displacement[part != Part.SKIN] == 0)  # eyeballs and mouth cavity keep their shape
    back = head.template[:, 2] < -0.04
    assert np.all(displacement[back] == 0)
    smile = EXPRESSION_NAMES.index("smile")
    assert displacement[:, smile].max() > 2 * MM


def test_detail_decoder_regenerates_bit_for_bit():
    assert export_detail_decoder() == DETAIL_DECODER_ASSET.read_bytes()


def test_detail_decoder_has_decas_io_and_wrinkle_scale(standin):
    session = onnxruntime.InferenceSession(str(DETAIL_DECODER_ASSET), providers=["CPUExecutionProvider"])
    (only_input,) = session.get_inputs()
    assert only_input.shape[1] == N_INPUT == 181
    decoder = DetailDecoder()
    rng = np.random.default_rng(0)
    for n in (1, 3):
        maps = decoder.decode(rng.normal(0, 0.1, (n, 3)), rng.normal(size=(n, 50)), rng.normal(size=(n, 128)))
        assert maps.shape == (n, 1, 256, 256) and maps.dtype == np.float32
        assert np.abs(maps).max() <= DISPLACEMENT_LIMIT
        assert 1e-4 < maps.std() < 3e-3  # millimetre-scale wrinkles, as DECA's
    # Raising the brows creases the forehead: more displacement there than at rest.
    brows = np.zeros((1, 50))
    brows[0, EXPRESSION_NAMES.index("brows_raise")] = 2.0
    uv = vertex_uv(standin.head)
    forehead = (standin.head.template[:, 1] > 0.045) & (standin.head.template[:, 2] > 0.05)
    at_rest = sample_uv_map(decoder.decode(np.zeros((1, 3)), np.zeros((1, 50)), np.zeros((1, 128))), uv)[0]
    raised = sample_uv_map(decoder.decode(np.zeros((1, 3)), brows, np.zeros((1, 128))), uv)[0]
    assert np.abs(raised - at_rest)[forehead].mean() > 2 * np.abs(raised - at_rest)[~forehead].mean()


def test_the_stand_in_pack_is_small():
    assert STANDIN_ASSET.stat().st_size + DETAIL_DECODER_ASSET.stat().st_size < 4_000_000
