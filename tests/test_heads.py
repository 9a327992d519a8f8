"""The HeadModel interface: skinning, landmarks and DECA's camera, on a small made-up head."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vtfset.heads import (
    HeadModel,
    HeadModelError,
    LandmarkEmbedding,
    crop_to_pixels,
    pixels_to_crop,
    project_orthographic,
)
from vtfset.heads.layout import (FLAME_PARENTS, JAW_ROTATION, N_EXPRESSION, N_JOINTS, N_POSE, N_POSE_FEATURES, N_SHAPE,
                                  Joint)
from vtfset.heads.lbs import rotation_matrices

N_VERTICES = 40
# Vertex groups of the test head, each skinned to one joint alone.
ROOT_ONLY = slice(0, 10)
JAW_ONLY = slice(10, 20)
NECK_ONLY = slice(20, 30)
# The last ten vertices blend all joints.
BLENDED = slice(30, 40)


def make_head(rng: np.random.Generator, *, correctives: bool = True) -> HeadModel:
    weights = np.zeros((N_VERTICES, N_JOINTS))
    weights[ROOT_ONLY, Joint.ROOT] = 1
    weights[JAW_ONLY, Joint.JAW] = 1
    weights[NECK_ONLY, Joint.NECK] = 1
    weights[BLENDED] = rng.dirichlet(np.ones(N_JOINTS), size=10)
    regressor = rng.random((N_JOINTS, N_VERTICES))
    return HeadModel(
        name="test head",
        template=rng.uniform(-0.1, 0.1, (N_VERTICES, 3)),
        shape_basis=rng.normal(0, 1e-3, (N_VERTICES, 3, N_SHAPE)),
        expression_basis=rng.normal(0, 1e-3, (N_VERTICES, 3, N_EXPRESSION)),
        pose_correctives=rng.normal(0, 1e-2, (N_VERTICES, 3, N_POSE_FEATURES)) if correctives else None,
        joint_regressor=regressor / regressor.sum(1, keepdims=True),
        skinning_weights=weights,
        parents=FLAME_PARENTS,
        faces=np.array([[0, 1, 2], [2, 3, 4], [10, 11, 12]]),
    )


def random_parameters(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return rng.normal(size=(n, N_SHAPE)), rng.normal(size=(n, N_EXPRESSION)), rng.normal(0, 0.4, (n, N_POSE))


def reference_skinning(head: HeadModel, shape: np.ndarray, exp: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Textbook LBS with 4x4 matrices, one frame and one vertex at a time, to check the vectorised code."""
    out = []
    for s, e, p in zip(shape, exp, pose):
        shaped = head.template + head.shape_basis @ s + head.expression_basis @ e
        joints = head.joint_regressor @ shaped
        rotvecs = np.zeros((N_JOINTS, 3))
        rotvecs[Joint.ROOT], rotvecs[Joint.JAW] = p[:3], p[3:]
        rotations = Rotation.from_rotvec(rotvecs).as_matrix()
        features = np.concatenate([(r - np.eye(3)).ravel() for r in rotations[1:]])
        posed = shaped + head.pose_correctives @ features if head.pose_correctives is not None else shaped
        world = []
        for j, parent in enumerate(head.parents):
            local = np.eye(4)
            local[:3, :3] = rotations[j]
            local[:3, 3] = joints[j] - (joints[parent] if parent >= 0 else 0)
            world.append(local if parent < 0 else world[parent] @ local)
        to_rest = [np.eye(4) for _ in world]
        for j, m in enumerate(to_rest):
            m[:3, 3] = -joints[j]
        skinning = [
            sum(w * world[j] @ to_rest[j] for j, w in enumerate(head.skinning_weights[v]))
            for v in range(len(posed))
        ]
        out.append([(m @ np.append(x, 1))[:3] for m, x in zip(skinning, posed)])
    return np.array(out)


def test_rotation_matrices_match_scipy_including_tiny_angles() -> None:
    rng = np.random.default_rng(0)
    rotvecs = np.concatenate([rng.normal(size=(20, 3)), [[0, 0, 0], [1e-7, 0, 0], [0, 2e-5, -1e-5]]])
    expected = Rotation.from_rotvec(rotvecs).as_matrix()
    np.testing.assert_allclose(rotation_matrices(np, rotvecs), expected, atol=1e-12)
    as_torch = rotation_matrices(torch, torch.from_numpy(rotvecs)).numpy()
    np.testing.assert_allclose(as_torch, expected, atol=1e-12)


def test_zero_pose_gives_template_plus_blendshapes() -> None:
    rng = np.random.default_rng(1)
    head = make_head(rng)
    shape, exp, _ = random_parameters(rng, 3)
    vertices = head.vertices(shape, exp, np.zeros((3, N_POSE)))
    expected = (
        head.template
        + np.einsum("vck,nk->nvc", head.shape_basis, shape)
        + np.einsum("vck,nk->nvc", head.expression_basis, exp)
    )
    np.testing.assert_allclose(vertices, expected, atol=1e-12)


def test_jaw_rotation_moves_only_jaw_weighted_vertices() -> None:
    rng = np.random.default_rng(2)
    head = make_head(rng, correctives=False)
    shape, exp, _ = random_parameters(rng, 1)
    pose = np.zeros((1, N_POSE))
    rest = head.vertices(shape, exp, pose)
    pose[:, JAW_ROTATION] = [0.3, 0.05, -0.02]
    opened = head.vertices(shape, exp, pose)

    moved = np.linalg.norm(opened - rest, axis=-1)[0] > 1e-9
    has_jaw_weight = head.skinning_weights[:, Joint.JAW] > 0
    np.testing.assert_array_equal(moved, has_jaw_weight)
    # Vertices skinned to the jaw alone turn rigidly about the jaw joint.
    jaw = (head.joint_regressor @ rest[0])[Joint.JAW]
    np.testing.assert_allclose(
        np.linalg.norm(opened[0, JAW_ONLY] - jaw, axis=-1), np.linalg.norm(rest[0, JAW_ONLY] - jaw, axis=-1)
    )


def test_pose_correctives_follow_the_jaw_rotation() -> None:
    rng = np.random.default_rng(3)
    head = make_head(rng)
    shape, exp, _ = random_parameters(rng, 1)
    pose = np.zeros((1, N_POSE))
    rest = head.vertices(shape, exp, pose)
    pose[:, JAW_ROTATION] = [0.3, 0.05, -0.02]
    opened = head.vertices(shape, exp, pose)
    # Vertices the jaw does not skin move by their corrective offset alone:
    # posedirs times (R - I) of the jaw, whose 9 entries follow the neck's.
    features = np.zeros(N_POSE_FEATURES)
    jaw_slot = (Joint.JAW - 1) * 9
    features[jaw_slot : jaw_slot + 9] = (
        Rotation.from_rotvec(pose[0, JAW_ROTATION]).as_matrix() - np.eye(3)
    ).ravel()
    still = head.skinning_weights[:, Joint.JAW] == 0
    np.testing.assert_allclose(
        opened[0, still] - rest[0, still], (head.pose_correctives @ features)[still], atol=1e-12
    )


def test_vertices_match_a_textbook_skinning() -> None:
    rng = np.random.default_rng(4)
    head = make_head(rng)
    parameters = random_parameters(rng, 3)
    np.testing.assert_allclose(head.vertices(*parameters), reference_skinning(head, *parameters), atol=1e-12)


@pytest.mark.parametrize(("dtype", "tolerance"), [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_numpy_and_torch_agree(dtype: torch.dtype, tolerance: float) -> None:
    rng = np.random.default_rng(5)
    head = make_head(rng)
    parameters = random_parameters(rng, 4)
    expected = head.vertices(*parameters)
    as_torch = head.vertices_torch(*(torch.as_tensor(p, dtype=dtype) for p in parameters))
    assert as_torch.dtype == dtype
    np.testing.assert_allclose(as_torch.numpy(), expected, atol=tolerance)


def test_torch_gradients_are_finite_at_rest_pose() -> None:
    rng = np.random.default_rng(6)
    head = make_head(rng)
    pose = torch.zeros(2, N_POSE, dtype=torch.float64, requires_grad=True)
    shape, exp = torch.zeros(2, N_SHAPE, dtype=torch.float64), torch.zeros(
        2, N_EXPRESSION, dtype=torch.float64
    )
    head.vertices_torch(shape, exp, pose).sum().backward()
    assert torch.isfinite(pose.grad).all()


def test_parameter_shapes_are_checked() -> None:
    head = make_head(np.random.default_rng(7))
    with pytest.raises(HeadModelError, match=r"exp must be N x 50,"):
        head.vertices(np.zeros((2, N_SHAPE)), np.zeros((2, 49)), np.zeros((2, N_POSE)))
    with pytest.raises(HeadModelError, match=r"pose must be N x 6"):
        head.vertices(np.zeros((2, N_SHAPE)), np.zeros((2, N_EXPRESSION)), np.zeros((3, N_POSE)))


def test_inconsistent_models_are_refused() -> None:
    head = make_head(np.random.default_rng(8))
    arguments = {
        name: getattr(head, name) for name in HeadModel.__dataclass_fields__ if not name.startswith("_")
    }
    with pytest.raises(HeadModelError, match=r"shape_basis has shape \(40, 3, 99\), expected \(40, 3, 100\)"):
        HeadModel(**{**arguments, "shape_basis": head.shape_basis[..., :99]})
    with pytest.raises(HeadModelError, match="earlier joint"):
        HeadModel(**{**arguments, "parents": (-1, 2, 0, 1, 1)})


def test_landmarks_on_faces_and_their_averages() -> None:
    rng = np.random.default_rng(9)
    head = make_head(rng)
    vertices = head.vertices(*random_parameters(rng, 2))
    embedding = LandmarkEmbedding.on_faces(
        head.faces, np.array([0, 1, 2]), np.array([[1, 0, 0], [0.2, 0.3, 0.5], [0, 0, 1]])
    )
    located = embedding.locate(vertices)
    np.testing.assert_allclose(located[:, 0], vertices[:, 0])
    np.testing.assert_allclose(located[:, 1], np.einsum("nkc,k->nc", vertices[:, [2, 3, 4]], [0.2, 0.3, 0.5]))
    np.testing.assert_allclose(located[:, 2], vertices[:, 12])

    centre = embedding.averaged([(0, 2), (1,)])
    np.testing.assert_allclose(
        centre.locate(vertices), np.stack([(located[:, 0] + located[:, 2]) / 2, located[:, 1]], 1)
    )
    np.testing.assert_allclose(
        centre.locate_torch(torch.from_numpy(vertices)).numpy(), centre.locate(vertices)
    )


def test_camera_maps_a_known_point_to_the_expected_pixel() -> None:
    point = np.array([[[0.1, 0.2, 0.3]]])
    cam = np.array([[2.0, 0.1, -0.05]])
    projected = project_orthographic(point, cam)
    # x = 2 * (0.1 + 0.1) = 0.4; y = -2 * (0.2 - 0.05) = -0.3 (image y points down); z = -2 * 0.3.
    np.testing.assert_allclose(projected, [[[0.4, -0.3, -0.6]]])
    # In a 512 crop: (0.4 + 1) * 256 and (-0.3 + 1) * 256, above the centre as the point is above the axis.
    np.testing.assert_allclose(crop_to_pixels(projected[..., :2], 512), [[[358.4, 179.2]]])
    np.testing.assert_allclose(
        pixels_to_crop(crop_to_pixels(projected[..., :2], 512), 512), projected[..., :2]
    )
    as_torch = project_orthographic(torch.from_numpy(point), torch.from_numpy(cam))
    np.testing.assert_allclose(as_torch.numpy(), projected)


def test_crop_corners_map_to_crop_edges() -> None:
    corners = np.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(crop_to_pixels(corners, 224), [[0, 0], [224, 224], [112, 112]])


@pytest.mark.parametrize("parents", [FLAME_PARENTS, (-1, 0, 0, 2, 1)], ids=["flame tree", "another tree"])
@pytest.mark.parametrize(("zero_shape", "still_head"), [(False, False), (True, False), (True, True)],
                         ids=["shaped", "neutral", "neutral, no head rotation"])
@pytest.mark.parametrize("correctives", [True, False], ids=["pose correctives", "none (the stand-in)"])
@pytest.mark.parametrize("picked", [[0, 12, 25, 31, 33, 39], [12, 31, 33, 39, 0, 25]],
                         ids=["the jaw's among the others", "the jaw's first"])
def test_a_subset_of_the_vertices_is_posed_as_the_whole_mesh_poses_it(parents, zero_shape, still_head,
                                                                       correctives, picked) -> None:
    # Metrics pose a few hundred vertices of a mesh: through FLAME's two transforms (the rigid
    # root's and the jaw's), or with another tree through the blended per-vertex transforms. The
    # picked vertices include some the jaw does not move, one it moves wholly (12) and some it
    # moves in part; the vertex metrics put the jaw's first, which the poser reads as one slice.
    rng = np.random.default_rng(9)
    head = dataclasses.replace(make_head(rng, correctives=correctives), parents=parents)
    shape, exp, pose = random_parameters(rng, 5)
    if zero_shape:
        shape = np.zeros_like(shape)
    if still_head:  # as the vertex metrics pose: the jaw alone turns
        pose[:, :3] = 0
    picked = np.array(picked)
    np.testing.assert_allclose(head.subset_poser(picked)(shape, exp, pose),
                               reference_skinning(head, shape, exp, pose)[:, picked], atol=1e-12)
