"""Head v3: ICT-FaceKit's head converted into FLAME's layout (vtfset/heads/ict_build.py).

The converter runs on a tiny ICT-FaceKit-like folder the tests write (a sphere for the skin, two
eyeballs with a cornea, boxes for teeth and gums; 100 identity modes and 53 expression shapes, the
jaw's opening an exact rotation plus a bend), so nothing of ICT-FaceKit is needed at test time; the
shipped asset is checked for what the pipeline relies on.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vtfset.heads.ict_build import FaceKitError, FaceKitLayout, build_arrays, read_facekit, rigid_rotation
from vtfset.heads.standin import Part, STANDIN_V3_ASSET, load_standin, standin_from_arrays
from vtfset.heads.layout import N_EXPRESSION, N_SHAPE

JAW_DEG, PIVOT = 20.0, np.array([0.0, -2.0, 1.0])  # the tiny head's jaw: about +x, through this point (cm)
NAMES = ["jawOpen", "browInnerUp_L", "browInnerUp_R", "cheekPuff_L", "cheekPuff_R"] + [f"shape{i:02d}" for i in range(48)]


def sphere(subdivisions: int, radius: float, centre) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions, radius)
    return np.asarray(mesh.vertices) + centre, np.asarray(mesh.faces)


def box(centre, size) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.box(extents=size)
    return np.asarray(mesh.vertices) + centre, np.asarray(mesh.faces)


def rotation_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def tiny_facekit(folder: Path) -> tuple[FaceKitLayout, np.ndarray]:
    """A FaceXModel folder of a tiny head, its layout, and the neutral vertices (cm)."""
    skin_vertices, skin_faces = sphere(4, 9.0, (0, 0, 0))
    parts = [(skin_vertices * [1.0, 2.0, 1.0], skin_faces),  # skin: 2562 vertices, tall enough to hold a neck's joints
             sphere(2, 1.2, (-3, 3, 7)), sphere(2, 1.2, (3, 3, 7)),  # the subject's right eye, then left
             box((0, -2.5, 6.5), (3, 0.6, 1)), box((0, -3.5, 6.5), (3, 0.6, 1)),  # upper, lower teeth
             box((0, -3.0, 5.0), (2, 1.0, 1))]  # gums
    starts = np.cumsum([0] + [len(v) for v, _ in parts])
    neutral = np.concatenate([v for v, _ in parts])
    for (v, _), start in zip(parts[1:3], starts[1:3]):  # a cornea: the eyes' fronts bulge
        front = v[:, 2] - v[:, 2].mean() > 1.0
        neutral[start + np.flatnonzero(front), 2] += 0.08
    faces = np.concatenate([f + s for (_, f), s in zip(parts, starts)])
    r = lambda k: range(int(starts[k]), int(starts[k + 1]))  # noqa: E731
    skin = r(0)
    # 68 landmark vertices on the front, two edges apart or more (a decimation cluster is smaller)
    grid = np.stack(np.meshgrid(np.arange(9) - 4.0, np.arange(8) - 3.5), -1).reshape(-1, 2)[:68] * [1.2, 2.4] + [0, 6]
    front = np.array([i for i in skin if neutral[i, 2] > 0])
    landmarks = front[np.argmin(np.linalg.norm(neutral[front, None, :2] - grid[None], axis=2), axis=0)]
    layout = FaceKitLayout(skin=skin, eye_right=r(1), eye_left=r(2), upper_teeth=r(3), lower_teeth=r(4), gums=r(5),
                           mouth_socket=range(skin.start, skin.start + 20), eye_sockets=range(skin.start + 20, skin.start + 40),
                           keep={"skin": 2200, "eye_right": 120, "eye_left": 120, "upper_teeth": 8, "lower_teeth": 8,
                                 "gums": 8})
    folder.mkdir(parents=True)
    write_obj(folder / "generic_neutral_mesh.obj", neutral, faces)
    rng = np.random.default_rng(0)
    for k in range(N_SHAPE):  # smooth identity modes: each a random linear field, 1 / (k + 1) as big
        field = (neutral @ rng.normal(0, 0.05, (3, 3))) / (k + 1)
        write_obj(folder / f"identity{k:03d}.obj", neutral + field, faces)
    below = neutral[:, 1] < -1.0
    jaw = neutral.copy()
    jaw[below] = (neutral[below] - PIVOT) @ rotation_x(JAW_DEG).T + PIVOT
    jaw[below & (neutral[:, 2] > 8.0), 2] += 0.1  # a bend no rotation makes: the pose corrective's share
    for name in NAMES:
        shape = jaw if name == "jawOpen" else neutral + rng.normal(0, 0.01, neutral.shape)
        write_obj(folder / f"{name}.obj", shape, faces)
    (folder / "vertex_indices.json").write_text(json.dumps({"expressions": NAMES,
                                                            "idx_to_landmark_verts": landmarks.tolist()}))
    return layout, neutral


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ict") / "FaceXModel"
    layout, neutral = tiny_facekit(folder)
    kit = read_facekit(folder)
    return kit, layout, build_arrays(kit, layout)


def test_the_converter_puts_the_facekit_head_in_flames_layout(converted):
    kit, layout, arrays = converted
    head = standin_from_arrays(arrays).head
    keep = arrays["source_vertex"]
    assert head.shape_basis.shape == (len(keep), 3, N_SHAPE) and head.expression_basis.shape[2] == N_EXPRESSION
    # Every kept vertex is an original one: its modes are ICT-FaceKit's own, in metres.
    np.testing.assert_allclose(head.shape_basis[:, :, 7], kit.identity[7][keep] * 0.01, atol=1e-6)
    names = list(arrays["expression_names"])
    assert len(names) == 50 and "jawOpen" not in names and names[0] == "browInnerUp" and names[1] == "cheekPuff"
    merged = kit.expressions["browInnerUp_L"] + kit.expressions["browInnerUp_R"]
    np.testing.assert_allclose(head.expression_basis[:, :, 0], merged[keep] * 0.01, atol=1e-6)
    assert set(kit.landmarks68) <= set(keep)  # the 68 points are kept vertices, weight 1
    assert 2100 <= np.sum(arrays["vertex_part"] == Part.SKIN) <= 2300  # decimated to about what was asked
    sclera = np.flatnonzero(arrays["vertex_part"] == Part.LEFT_EYE)  # the image's left: the subject's right, -x
    assert (head.template[sclera, 0] < 0).all()
    dark = arrays["albedo_mean"][sclera, 0] < 0.3  # the cornea is the iris's colour, the rest white
    assert 0 < dark.mean() < 0.5 and (head.template[sclera[dark], 2] > head.template[sclera, 2].mean()).all()


def test_the_jaw_joint_reproduces_the_jaw_shape(converted):
    kit, layout, arrays = converted
    head = standin_from_arrays(arrays).head
    assert float(arrays["jaw_open_rad"]) == pytest.approx(np.radians(JAW_DEG), abs=1e-5)
    keep = arrays["source_vertex"]
    pose = np.zeros((1, 6))
    pose[0, 3] = arrays["jaw_open_rad"]
    opened = head.vertices(np.zeros((1, 100)), np.zeros((1, 50)), pose)[0]
    target = head.template + kit.expressions["jawOpen"][keep] * 0.01
    assert np.abs(opened - target).max() < 2e-5  # metres: float16's rounding of the corrective
    assert np.abs(head.vertices(np.zeros((1, 100)), np.zeros((1, 50)), np.zeros((1, 6)))[0] - head.template).max() < 1e-7
    # The lower teeth's rotation: the pivot found is on the true axis.
    lower = np.arange(layout.lower_teeth.start, layout.lower_teeth.stop)
    rotation, pivot = rigid_rotation(kit.neutral[lower], kit.neutral[lower] + kit.expressions["jawOpen"][lower])
    np.testing.assert_allclose(rotation, rotation_x(JAW_DEG), atol=1e-5)  # the OBJs keep 6 decimals
    np.testing.assert_allclose(pivot[1:], PIVOT[1:], atol=1e-4)


def test_the_conversion_is_the_same_bytes_each_time(converted, tmp_path):
    kit, layout, arrays = converted
    again = build_arrays(kit, layout)
    assert arrays.keys() == again.keys()
    for key in arrays:
        assert np.array_equal(arrays[key], again[key]), key


def test_a_folder_that_is_not_facekit_is_refused_naming_the_file(converted, tmp_path):
    from vtfset.cli import main

    (tmp_path / "empty").mkdir()
    with pytest.raises(FaceKitError, match="vertex_indices.json"):
        read_facekit(tmp_path / "empty")
    assert main(["models", "build-head", "--ict", str(tmp_path / "empty"), "--out", str(tmp_path / "h.npz")]) == 2
    assert not (tmp_path / "h.npz").exists()


def test_the_shipped_v3_head_is_a_human_face_the_face_mesh_reads(tmp_path):
    from vtfset.face.mesh import FaceMesh, roi_from_five, roi_from_landmarks
    from vtfset.heads.render import AMBIENT_LIGHT, HeadRenderer, crop_view

    standin = load_standin(STANDIN_V3_ASSET)
    head = standin.head
    assert (STANDIN_V3_ASSET.parent / "ICT-FaceKit-LICENSE.txt").read_text().count("MIT License") == 1
    assert STANDIN_V3_ASSET.stat().st_size < 10e6
    pose = np.zeros((3, 6))
    pose[:, 3] = [0.0, 0.15, 0.3]
    lips = head.landmarks68.locate(head.vertices(np.zeros((3, 100)), np.zeros((3, 50)), pose))
    gap = np.linalg.norm(lips[:, 62] - lips[:, 66], axis=1)
    assert gap[0] < 0.002 < gap[1] < gap[2]  # the jaw joint opens the mouth
    vertices = head.vertices(np.zeros((1, 100)), np.zeros((1, 50)), np.zeros((1, 6)))[0]
    rest = head.landmarks68.locate(vertices[None])[0]
    cam = np.array([2.0 / (1.45 * np.ptp(rest[:, 0])), *(-rest[:, :2].mean(0))])  # framed as the crop stage frames it
    view = crop_view(cam, 512)
    with HeadRenderer(head.faces) as renderer:
        rgb = renderer.render(vertices, standin.albedo.mean, AMBIENT_LIGHT, view).rgb
    image = np.where(rgb.any(-1, keepdims=True), rgb, np.uint8(128))
    mesh = FaceMesh(1)
    five = view.project(head.landmarks5.locate(vertices[None])[0]) - 0.5
    points, presence = mesh.landmarks(image, roi_from_five(five, (255.5, 255.5), 512 * 1.2))
    points, presence = mesh.landmarks(image, roi_from_landmarks(points))
    assert presence > 0.8
    # Face Mesh's eyes and mouth corners land on the head's (measured 1-9 px on this 512 crop). Not
    # its nose: under this flat light the nose has no shading, and Face Mesh puts its tip 18 px low.
    from vtfset.heads.layout import MESH_FIVE_POINT_GROUPS

    found = np.array([points[list(group), :2].mean(0) + 0.5 for group in MESH_FIVE_POINT_GROUPS])
    five = view.project(head.landmarks5.locate(vertices[None])[0])
    assert (np.linalg.norm(found - five, axis=1)[[0, 1, 3, 4]] < 20).all()
