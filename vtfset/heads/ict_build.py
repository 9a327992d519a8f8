"""Head v3 of the stand-in pack: ICT-FaceKit's head in FLAME's parameter layout, derived by this code.

ICT-FaceKit (github.com/ICT-VGL/ICT-FaceKit, MIT licence, USC Institute for Creative Technologies)
publishes a scanned human head as OBJ files: a neutral mesh, 100 identity modes (each the neutral
plus one standard deviation along its principal component) and 53 ARKit-named expression shapes,
all in one topology, centimetres, y up, +z forward, +x the subject's left (FLAME's frame). This
module reads that folder (`vtfset models build-head --ict DIR`) and writes the asset the stand-in
loader reads (vtfset/heads/standin.py); the asset ships with ICT-FaceKit's licence notice.

What the conversion does, and why:
- **Parts.** The skin (face, head, neck, the mouth and eye sockets: one closed surface but for the
  neck), both eyeballs, the teeth and the gums with the tongue. The tear film, eyelashes and the
  eyes' shading pieces are dropped: they are rendering tricks, not surfaces Face Mesh or a
  reviewer reads.
- **Fewer vertices.** 24,591 kept vertices would make every render, fit and training render 9x
  the stand-in v2's cost and the asset too big to ship, so each part is decimated (quadric edge
  collapse, fast-simplification) and each decimated vertex is then moved back onto one original
  vertex of its cluster: every kept vertex carries ICT's exact neutral position, identity modes and
  expression shapes, nothing interpolated. The 68 landmark vertices are always kept.
- **Shape.** The 100 identity modes in metres: ICT's coefficients are N(0, 1), as FLAME's are.
- **Jaw.** FLAME opens the jaw with a joint, ICT with a shape (`jawOpen`). The lower teeth move
  rigidly in it, so their rotation (Kabsch) gives the jaw's axis, angle and pivot; each vertex's jaw
  weight is the share of that rotation its `jawOpen` motion follows, and the remainder a pose
  corrective, driven by the jaw's rotation as FLAME's are: the jaw rotation at the fitted angle
  gives `jawOpen` back exactly (tests/test_ict_head.py).
- **Expression.** The other 52 shapes less two left/right pairs merged (browInnerUp, cheekPuff, as
  MediaPipe's blendshapes have them) are exactly FLAME's 50. Unlike FLAME's, these coefficients are
  blendshape weights in [0, 1].
- **Albedo.** ICT-FaceKit ships no texture. The per-vertex albedo is ours (a skin tone, redder lips,
  darker brows, white sclera with the iris on its cornea, teeth, gums, a dark mouth, and a small
  linear model of tone and redness across people); `write_asset` then takes the skin's from a
  photograph of a person (`photo_albedo`), which Face Mesh reads far better on renders.
- **No UVs yet**: the detail decoder's UV layout for this head is not made (issue 41).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.heads.layout import FLAME_PARENTS, N_EXPRESSION, N_JOINTS, N_POSE_FEATURES, N_SHAPE, Joint
from vtfset.heads.standin import N_ALBEDO, Part, standin_from_arrays

CM = 0.01  # ICT-FaceKit's unit, in metres
JAW_SHAPE = "jawOpen"
# Pairs merged into one expression, as MediaPipe's blendshapes have them (ICT-FaceKit splits them).
MERGED = {"browInnerUp": ("browInnerUp_L", "browInnerUp_R"), "cheekPuff": ("cheekPuff_L", "cheekPuff_R")}


@dataclass(frozen=True)
class FaceKitLayout:
    """Which ICT-FaceKit vertices are which part (its README's "Face Model Topology"), and how many
    vertices each part keeps after decimation."""

    skin: range
    # Each eyeball's sclera, whose front bulges into the cornea. The iris sits inside it, hidden
    # (ICT-FaceKit renders the cornea transparent), so it is not kept: the cornea takes its colour.
    eye_right: range  # the subject's right eye (-x): the image's left, Part.LEFT_EYE
    eye_left: range
    upper_teeth: range
    lower_teeth: range
    gums: range  # gums and tongue
    mouth_socket: range  # within the skin: the cavity behind the lips
    eye_sockets: range  # within the skin: behind the eyeballs
    keep: dict  # part name -> vertices after decimation

    def parts(self) -> dict[str, range]:
        return {"skin": self.skin, "eye_right": self.eye_right, "eye_left": self.eye_left,
                "upper_teeth": self.upper_teeth, "lower_teeth": self.lower_teeth, "gums": self.gums}


# ICT-FaceKit's published index ranges (inclusive in its README; Python ranges here).
FACEKIT = FaceKitLayout(
    skin=range(0, 14062), eye_right=range(23021, 23791), eye_left=range(21451, 22221), upper_teeth=range(17039, 19247),
    lower_teeth=range(19247, 21451), gums=range(14062, 17039), mouth_socket=range(11248, 13294),
    eye_sockets=range(13294, 14062),
    keep={"skin": 5200, "eye_right": 260, "eye_left": 260, "upper_teeth": 360, "lower_teeth": 360, "gums": 480},
)


# Where the head sits, from the stand-in v2 (vtfset/heads/standin_build.py) so poses and cameras mean
# the same on both: the midpoint of the 12 iBUG eye points, and the root and neck joints relative to
# it for v2's distance between its eye joints (the v3 head, a real person's, is 1.5x as wide).
EYES_AT = np.array([0.0, 0.0143, 0.0519])
STANDIN_V2_EYE_DISTANCE = 4.08  # centimetres between v2's eye joints
ROOT_FROM_EYES = np.array([0.0, -13.27, -7.09])  # centimetres, at v2's eye distance
NECK_FROM_EYES = np.array([0.0, -10.33, -5.95])
REGRESSOR_VERTICES = (100, 400, 1600, 6400)  # each joint: a convex combination of that many nearest vertices
SUM_WEIGHT = 1e3  # how hard the regressor's weights are held to summing to 1


# The albedo's colours (linear RGB): ICT-FaceKit has none.
SKIN = np.array([0.56, 0.38, 0.30])
LIPS = np.array([0.50, 0.22, 0.20])
BROW = np.array([0.16, 0.10, 0.07])
BROW_FADE_M = 0.007
SCLERA = np.array([0.80, 0.78, 0.74])
IRIS = np.array([0.20, 0.11, 0.05])
PUPIL = np.array([0.02, 0.02, 0.02])
PUPIL_SHARE = 0.45  # the pupil's radius over the iris's
CORNEA_BULGE = 1.03  # sclera vertices this much further from the eye's centre than most are its cornea
MOUTH = np.array([0.12, 0.03, 0.03])
TEETH = np.array([0.78, 0.74, 0.62])
GUMS = np.array([0.55, 0.20, 0.20])


# The photo albedo (photo_albedo): the head's render that Face Mesh reads against the photograph.
PHOTO_FRAMING = 1.45  # the render's side over the 68 points' span, as the crop stage frames a face
PHOTO_RENDER_PX = 512
# Light from the viewer's side and above (SH bands z and y, in the crop camera's frame: y down, z away)
# on top of the renderer's ambient: a face Face Mesh can read (a flat-lit face has no nose).
PHOTO_LIGHT_BANDS = {3: -0.35, 2: -0.15}
SHADING_M = 0.02  # the photograph's broad light: brightness averaged over this radius
FADE_M = 0.015  # where the photograph stops, its colour fades into the face's median over this


class FaceKitError(ValueError):
    """An ICT-FaceKit folder that cannot be converted; the message names the file."""


@dataclass(frozen=True)
class FaceKit:
    """The folder's meshes: positions in centimetres, all in the neutral's vertex order."""

    neutral: np.ndarray  # V x 3
    polygons: list[list[int]]  # the neutral's faces (quads and triangles)
    identity: np.ndarray  # 100 x V x 3, each mode's offset from the neutral
    expressions: dict[str, np.ndarray]  # name -> V x 3 offset
    landmarks68: np.ndarray  # 68 vertex indices, iBUG order


def read_obj(path: Path) -> tuple[np.ndarray, list[list[int]]]:
    """An OBJ's vertices and polygons (0-based vertex indices), in the file's order. Written here
    rather than loaded with trimesh because trimesh re-indexes vertices at UV seams, which would break
    the one-to-one vertex order all of ICT-FaceKit's files share."""
    vertices, polygons = [], []
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.startswith("v "):
                    vertices.append(line.split()[1:4])
                elif line.startswith("f "):
                    polygons.append([int(token.split("/")[0]) - 1 for token in line.split()[1:]])
    except OSError as e:
        raise FaceKitError(f"{path}: cannot read ({e.strerror})") from None
    except ValueError:
        raise FaceKitError(f"{path}: not an OBJ mesh (a face line with a bad index)") from None
    return np.asarray(vertices, dtype=np.float64), polygons


def read_facekit(folder: Path) -> FaceKit:
    folder = Path(folder)
    config = folder / "vertex_indices.json"
    try:
        indices = json.loads(config.read_text(encoding="utf-8"))
        names, landmarks = list(indices["expressions"]), np.asarray(indices["idx_to_landmark_verts"], np.int64)
    except (OSError, ValueError, KeyError) as e:
        raise FaceKitError(f"{config}: expected ICT-FaceKit's vertex_indices.json with expressions and "
                           f"idx_to_landmark_verts ({e})") from None
    neutral, polygons = read_obj(folder / "generic_neutral_mesh.obj")

    def offset(name: str) -> np.ndarray:
        vertices, _ = read_obj(folder / f"{name}.obj")
        if vertices.shape != neutral.shape:
            raise FaceKitError(f"{folder / name}.obj: {len(vertices)} vertices, expected the neutral's {len(neutral)}")
        return vertices - neutral

    identity = np.stack([offset(f"identity{k:03d}") for k in range(N_SHAPE)])
    return FaceKit(neutral, polygons, identity, {name: offset(name) for name in names}, landmarks)


def triangles(polygons: list[list[int]]) -> np.ndarray:
    """Polygons as a fan of triangles each."""
    return np.asarray([[p[0], p[i], p[i + 1]] for p in polygons for i in range(1, len(p) - 1)], dtype=np.int64)


def decimate(vertices: np.ndarray, faces: np.ndarray, keep_vertices: int, must_keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kept original vertex indices, faces over them): quadric decimation to about `keep_vertices`,
    each decimated vertex moved back onto the original vertex of its cluster nearest to it (a vertex
    of `must_keep` wins its cluster)."""
    import fast_simplification

    used = np.unique(faces)
    local = np.full(len(vertices), -1)
    local[used] = np.arange(len(used))
    points, tris = vertices[used], local[faces]
    if keep_vertices >= len(used):
        return used, tris
    target = int(round(len(tris) * keep_vertices / len(used)))
    _, _, collapses = fast_simplification.simplify(points, tris, target_count=target, return_collapses=True)
    placed, new_faces, cluster = fast_simplification.replay_simplification(
        points.astype(np.float32), tris.astype(np.int32), collapses)
    chosen = np.full(len(placed), -1)
    best = np.full(len(placed), np.inf)
    distance = np.linalg.norm(points - placed[cluster], axis=1)
    forced = np.isin(used, must_keep)
    distance[forced] = -1.0
    for i in np.argsort(distance, kind="stable"):
        j = cluster[i]
        if forced[i] and chosen[j] >= 0:
            raise FaceKitError(f"landmark vertices {used[chosen[j]]} and {used[i]} fell into one cluster: keep "
                               "more vertices")
        if distance[i] < best[j]:
            best[j], chosen[j] = distance[i], i
    new_faces = np.asarray(new_faces, dtype=np.int64)
    new_faces = new_faces[(new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2])
                          & (new_faces[:, 0] != new_faces[:, 2])]
    return used[chosen], new_faces


def rigid_rotation(before: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R and pivot p with after ~ R (before - p) + p (Kabsch); the pivot is the point of
    the rotation's axis nearest the points' centroid."""
    centre_b, centre_a = before.mean(0), after.mean(0)
    u, _, vt = np.linalg.svd((before - centre_b).T @ (after - centre_a))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    # after = R before + t with t = centre_a - R centre_b; a pivot solves (I - R) p = t, a line.
    t = centre_a - rotation @ centre_b
    # rcond: the axis direction is the singular one, left at the centroid.
    pivot = centre_b + np.linalg.lstsq(np.eye(3) - rotation, t - (np.eye(3) - rotation) @ centre_b, rcond=1e-6)[0]
    return rotation, pivot


def regressor_row(vertices: np.ndarray, members: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Non-negative weights summing to 1 over the `members` nearest `target` that make it: a joint
    regressor row that moves with the surface, as FLAME's do. The nearest are taken in widening
    rings until they surround the joint."""
    from scipy.optimize import nnls

    order = members[np.argsort(np.linalg.norm(vertices[members] - target, axis=1))]
    for count in REGRESSOR_VERTICES:
        near = order[:count]
        a = np.vstack([vertices[near].T, SUM_WEIGHT * np.ones(len(near))])
        weights, _ = nnls(a, np.append(target, SUM_WEIGHT))
        if np.linalg.norm(weights @ vertices[near] - target) < 1e-7 and abs(weights.sum() - 1) < 1e-7:
            row = np.zeros(len(vertices))
            row[near] = weights
            return row
    raise FaceKitError(f"a joint at {np.round(target, 4)} lies outside the vertices chosen to regress it")


def sphere_centre(points: np.ndarray) -> np.ndarray:
    """The centre of the sphere through points, least squares (|x|^2 = 2 c.x + k)."""
    a = np.hstack([2 * points, np.ones((len(points), 1))])
    return np.linalg.lstsq(a, (points ** 2).sum(1), rcond=None)[0][:3]


def expression_basis(kit: FaceKit) -> tuple[list[str], np.ndarray]:
    """FLAME's 50 expressions from ICT-FaceKit's shapes: all but the jaw's opening, two left/right
    pairs merged (at the first one's place); names and a 50 x V x 3 stack of offsets."""
    names, offsets = [], []
    for name, offset in kit.expressions.items():
        if name == JAW_SHAPE:
            continue
        merged = next((m for m, pair in MERGED.items() if name in pair), None)
        if merged is None:
            names.append(name)
            offsets.append(offset)
        elif name == MERGED[merged][0]:
            names.append(merged)
            offsets.append(sum(kit.expressions[n] for n in MERGED[merged]))
    if len(names) != N_EXPRESSION:
        raise FaceKitError(f"{len(names)} expressions after merging {', '.join(MERGED)} and taking {JAW_SHAPE} as "
                           f"the jaw's joint, expected {N_EXPRESSION}")
    return names, np.stack(offsets)


@dataclass(frozen=True)
class Jaw:
    rotation: np.ndarray  # 3 x 3, the jaw's rotation in jawOpen
    pivot: np.ndarray  # 3, its joint (centimetres, the neutral's frame)
    weights: np.ndarray  # V, each vertex's jaw skinning weight
    corrective: np.ndarray  # V x 3, at rest: what the skinned rotation lacks of jawOpen (centimetres)


def fit_jaw(neutral: np.ndarray, jaw_open: np.ndarray, lower_teeth: np.ndarray) -> Jaw:
    """The jaw joint that reproduces jawOpen: the lower teeth's rigid rotation, each vertex's share
    of it and the rest."""
    rotation, pivot = rigid_rotation(neutral[lower_teeth], neutral[lower_teeth] + jaw_open[lower_teeth])
    rotated = (neutral - pivot) @ rotation.T + pivot
    swing = rotated - neutral
    reach = (swing ** 2).sum(1)
    weights = np.where(reach > 1e-12, (jaw_open * swing).sum(1) / np.maximum(reach, 1e-12), 0.0)
    weights = np.clip(weights, 0.0, 1.0)
    weights[lower_teeth] = 1.0
    # Pose correctives are added before skinning (as FLAME's): what is left after the skinned
    # rotation, taken back through each vertex's blended transform ((1 - w) I + w R).
    blended = (1 - weights)[:, None, None] * np.eye(3) + weights[:, None, None] * rotation
    corrective = np.linalg.solve(blended, (jaw_open - weights[:, None] * swing)[..., None])[..., 0]
    return Jaw(rotation, pivot, weights, corrective)


def pose_correctives(rotation: np.ndarray, corrective: np.ndarray) -> np.ndarray:
    """V x 3 x 36 correctives driven by FLAME's pose features (R - I of every joint but the root),
    the smallest that give `corrective` at the jaw's `rotation` (and nothing at rest)."""
    features = np.zeros(N_POSE_FEATURES)
    start = (Joint.JAW - 1) * 9
    features[start:start + 9] = (rotation - np.eye(3)).ravel()
    return np.einsum("vc,k->vck", corrective, features / (features @ features))


def albedo_model(neutral_m: np.ndarray, part: np.ndarray, eyes: list, landmarks: np.ndarray,
                 mouth: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex linear-RGB albedo (V x 3) and a tone / redness / lip model (V x 3 x 50): ours, as
    ICT-FaceKit ships no texture. `eyes`: (centre, vertices) of each eyeball."""
    mean = np.tile(SKIN, (len(neutral_m), 1))
    at = neutral_m[landmarks]
    face = (part == Part.SKIN) & ~mouth["socket_mask"]
    # Lips: skin in front of the mouth, inside the outer lip contour (iBUG 48-59) seen from the front.
    from matplotlib.path import Path as Polygon

    lips = Polygon(at[48:60, :2]).contains_points(neutral_m[:, :2]) & (neutral_m[:, 2] > at[48:60, 2].min() - 0.01)
    lips &= face
    mean[lips] = LIPS
    # Brows: darker towards the brow lines (iBUG 17-21, 22-26), fading out over BROW_FADE_M.
    for start in (17, 22):
        line = at[start:start + 5]
        distance = np.min(np.linalg.norm(neutral_m[:, None] - line[None], axis=2), axis=1)
        share = np.clip(1 - distance / BROW_FADE_M, 0, 1)[:, None] * (face & (neutral_m[:, 2] > line[:, 2].min() - 0.01))[:, None]
        mean = mean * (1 - share) + BROW * share
    # Eyes: the sclera's bulge (the cornea) takes the iris's colour, its centre the pupil's.
    for centre, sclera in eyes:
        mean[sclera] = SCLERA
        offset = neutral_m[sclera] - centre
        reach = np.linalg.norm(offset, axis=1)
        cornea = (reach > np.median(reach) * CORNEA_BULGE) & (offset[:, 2] > 0)  # the front half: +z
        forward = offset[cornea].mean(0)
        cos = offset @ (forward / np.linalg.norm(forward)) / reach
        iris_cos = cos[cornea].min()
        mean[sclera[cos >= iris_cos]] = IRIS
        mean[sclera[cos >= 1 - (1 - iris_cos) * PUPIL_SHARE ** 2]] = PUPIL
    mean[mouth["socket"]] = MOUTH
    mean[mouth["teeth"]] = TEETH
    mean[mouth["gums"]] = GUMS
    basis = np.zeros((len(neutral_m), 3, N_ALBEDO))
    basis[face, :, 0] = -0.22 * mean[face]  # tone: darker with tex[0] > 0
    basis[face, :, 1] = [0.04, -0.015, -0.015]  # redness
    basis[lips, :, 2] = [-0.06, -0.03, -0.02]  # lip colour
    return mean, basis


def build_arrays(kit: FaceKit, layout: FaceKitLayout = FACEKIT) -> dict[str, np.ndarray]:
    """The stand-in asset's arrays (vtfset/heads/standin.py reads them) from a read folder."""
    faces_all = triangles(kit.polygons)
    owner = np.full(len(kit.neutral), -1)
    for index, vertices in enumerate(layout.parts().values()):
        owner[vertices.start:vertices.stop] = index
    kept, faces = [], []
    for index, (name, vertices) in enumerate(layout.parts().items()):
        part_faces = faces_all[(owner[faces_all] == index).all(1)]
        chosen, part_tris = decimate(kit.neutral, part_faces, layout.keep[name], kit.landmarks68)
        faces.append(part_tris + sum(len(k) for k in kept))
        kept.append(chosen)
    keep = np.concatenate(kept)
    faces = np.concatenate(faces)
    where = {int(v): i for i, v in enumerate(keep)}
    if any(int(v) not in where for v in kit.landmarks68):
        raise FaceKitError("a landmark vertex lies outside the kept parts")

    names, expressions = expression_basis(kit)
    lower = np.flatnonzero(np.isin(keep, np.arange(layout.lower_teeth.start, layout.lower_teeth.stop)))
    neutral = kit.neutral[keep]
    jaw = fit_jaw(neutral, kit.expressions[JAW_SHAPE][keep], lower)
    # The eyes' centres put the head where the stand-in's was: their midpoint at the same spot.
    eye_verts = {eye: np.flatnonzero(np.isin(keep, np.arange(r.start, r.stop)))
                 for eye, r in (("right", layout.eye_right), ("left", layout.eye_left))}
    centres = {eye: sphere_centre(neutral[v]) for eye, v in eye_verts.items()}
    landmarks = np.asarray([where[int(v)] for v in kit.landmarks68])
    origin = neutral[landmarks[36:48]].mean(0) - EYES_AT / CM
    neutral_m = (neutral - origin) * CM

    part = np.full(len(keep), Part.SKIN, dtype=np.int8)
    part[eye_verts["right"]] = Part.LEFT_EYE  # the image's left
    part[eye_verts["left"]] = Part.RIGHT_EYE
    in_range = lambda r: np.isin(keep, np.arange(r.start, r.stop))  # noqa: E731
    socket = in_range(layout.mouth_socket)
    teeth = in_range(layout.upper_teeth) | in_range(layout.lower_teeth)
    gums = in_range(layout.gums)
    part[socket | teeth | gums] = Part.MOUTH
    eyes = [((centres[eye] - origin) * CM, eye_verts[eye]) for eye in ("right", "left")]
    mean, basis = albedo_model(neutral_m, part, eyes, landmarks,
                               {"socket": socket, "socket_mask": socket | in_range(layout.eye_sockets),
                                "teeth": teeth, "gums": gums})

    # Joints: root and neck where the stand-in v2 has them relative to its eyes, scaled to this
    # head's eye distance; the jaw at the fitted pivot; each eye at its sphere's centre. Each is an
    # convex combination of vertices, so it moves with the identity.
    scale = np.linalg.norm(centres["left"] - centres["right"]) / STANDIN_V2_EYE_DISTANCE
    targets = {Joint.ROOT: EYES_AT + ROOT_FROM_EYES * scale * CM, Joint.NECK: EYES_AT + NECK_FROM_EYES * scale * CM,
               Joint.JAW: (jaw.pivot - origin) * CM, Joint.RIGHT_EYE: (centres["left"] - origin) * CM,
               Joint.LEFT_EYE: (centres["right"] - origin) * CM}
    skin = np.flatnonzero(part == Part.SKIN)
    members = {Joint.ROOT: skin, Joint.NECK: skin, Joint.JAW: np.flatnonzero(~np.isin(part, (Part.LEFT_EYE, Part.RIGHT_EYE))),
               Joint.LEFT_EYE: eye_verts["right"], Joint.RIGHT_EYE: eye_verts["left"]}
    regressor = np.zeros((N_JOINTS, len(keep)))
    for joint, target in targets.items():
        regressor[joint] = regressor_row(neutral_m, members[joint], target)

    weights = np.zeros((len(keep), N_JOINTS))
    weights[:, Joint.JAW] = jaw.weights
    weights[:, Joint.NECK] = 1.0 - jaw.weights
    weights[eye_verts["right"]] = np.eye(N_JOINTS)[Joint.LEFT_EYE]
    weights[eye_verts["left"]] = np.eye(N_JOINTS)[Joint.RIGHT_EYE]
    half = np.float16
    return {
        "template": neutral_m.astype(np.float32),
        "shape_basis": (kit.identity[:, keep] * CM).transpose(1, 2, 0).astype(half),
        "expression_basis": (expressions[:, keep] * CM).transpose(1, 2, 0).astype(half),
        "pose_correctives": pose_correctives(jaw.rotation, jaw.corrective * CM).astype(half),
        "joint_regressor": regressor.astype(np.float32),
        "skinning_weights": weights.astype(np.float32),
        "parents": np.asarray(FLAME_PARENTS, dtype=np.int32),
        "faces": faces.astype(np.int32),
        "landmarks68_vertex_index": landmarks[:, None].astype(np.int32),
        "landmarks68_weights": np.ones((len(landmarks), 1), dtype=np.float32),
        "albedo_mean": mean.astype(np.float32),
        "albedo_basis": basis.astype(half),
        "vertex_part": part,
        "expression_names": np.asarray(names),
        "source_vertex": keep.astype(np.int32),
        "jaw_open_rad": np.float32(np.linalg.norm(rotvec_of(jaw.rotation))),
    }


def photo_albedo(arrays: dict[str, np.ndarray], photo: np.ndarray) -> np.ndarray:
    """The skin's albedo taken from a photograph of a face (RGB uint8): the head rendered from the
    front and the photograph both read by Face Mesh, the render's points carried onto the photo's by
    a piecewise-affine warp, each front skin vertex coloured from the photo where its point lands.
    The photograph's broad shading is divided out (a vertex's brightness over its neighbourhood's),
    so brows, lips and skin tone come from the person and the light from the renderer. Skin the
    photo does not show (scalp, ears, neck) takes the face's median colour, fading in at the edge."""
    from scipy.spatial import cKDTree
    from skimage.transform import PiecewiseAffineTransform

    from vtfset.face.mesh import FaceMesh, roi_from_five, roi_from_landmarks
    from vtfset.face.retinaface import RetinaFace
    from vtfset.heads.render import AMBIENT_LIGHT, HeadRenderer, crop_view, vertex_normals

    standin = standin_from_arrays(arrays)
    head, mean = standin.head, standin.albedo.mean.astype(np.float64)
    rest = head.landmarks68.locate(head.template[None])[0]
    view = crop_view(np.array([2.0 / (PHOTO_FRAMING * np.ptp(rest[:, 0])), *(-rest[:, :2].mean(0))]), PHOTO_RENDER_PX)
    light = np.array(AMBIENT_LIGHT, dtype=np.float64).reshape(9, 3)
    for band, value in PHOTO_LIGHT_BANDS.items():
        light[band] += value
    with HeadRenderer(head.faces) as renderer:
        render = renderer.render(head.template, mean, light, view).rgb
    render = np.where(render.any(-1, keepdims=True), render, np.uint8(128))
    mesh = FaceMesh(1)

    def read(image: np.ndarray, five: np.ndarray) -> np.ndarray:
        points, _ = mesh.landmarks(image, roi_from_five(five, tuple(five.mean(0)), 4 * np.ptp(five[:, 0])))
        for _ in range(2):
            points, presence = mesh.landmarks(image, roi_from_landmarks(points))
        if presence < 0.5:
            raise FaceKitError("Face Mesh finds no face on the head's render or the photograph")
        return points[:, :2]

    faces = RetinaFace().detect(photo)
    if not faces:
        raise FaceKitError("no face found on the albedo photograph")
    on_photo = read(photo, max(faces, key=lambda f: f.score).landmarks)
    on_render = read(render, view.project(head.landmarks5.locate(head.template[None])[0]) - 0.5)
    warp = PiecewiseAffineTransform.from_estimate(on_render, on_photo)
    part = arrays["vertex_part"]
    skin = np.flatnonzero(part == Part.SKIN)
    facing = vertex_normals(head.template, head.faces)[skin, 2] > 0.3
    seen = skin[facing]
    at = warp(view.project(head.template[seen]) - 0.5)
    inside = np.isfinite(at).all(1) & (at >= 0).all(1) & (at < [photo.shape[1] - 1, photo.shape[0] - 1]).all(1)
    seen, at = seen[inside], at[inside]
    colour = cv2_bilinear(photo, at) / 255.0
    # The photograph's broad light: each vertex's brightness over its neighbours' within SHADING_M.
    tree = cKDTree(head.template[seen])
    brightness = colour.mean(1)
    broad = np.array([brightness[group].mean() for group in tree.query_ball_point(head.template[seen], SHADING_M)])
    colour *= (np.median(broad) / broad)[:, None]
    out = mean.copy()
    tone = np.median(colour, 0)
    # Fade from the photo's colour to the tone over FADE_M towards where the photo stops.
    edge, nearest = tree.query(head.template[skin])
    share = np.clip(1 - edge / FADE_M, 0, 1)
    out[skin] = share[:, None] * colour[nearest] + (1 - share[:, None]) * tone
    out[seen] = colour
    return np.clip(out, 0, 1)


def cv2_bilinear(image: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The image's colours at continuous pixel positions (x, y), bilinear."""
    import cv2

    x, y = at[:, 0].astype(np.float32)[None], at[:, 1].astype(np.float32)[None]
    return cv2.remap(image.astype(np.float32), x, y, cv2.INTER_LINEAR)[0]


def rotvec_of(rotation: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotation).as_rotvec()


def write_asset(folder: Path, out: Path, layout: FaceKitLayout = FACEKIT) -> Path:
    """Convert an ICT-FaceKit FaceXModel folder into the stand-in head asset `out` (.npz), its skin's
    albedo from scikit-image's astronaut photograph (Eileen Collins, NASA: public domain)."""
    from skimage import data

    arrays = build_arrays(read_facekit(folder), layout)
    arrays["albedo_mean"] = photo_albedo(arrays, data.astronaut()).astype(np.float32)
    out = Path(out)
    partial = out.with_name(out.name + ".partial.npz")
    np.savez_compressed(partial, **arrays)
    partial.replace(out)
    return out
