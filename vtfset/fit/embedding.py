"""Where Face Mesh's 468 points sit on a head model: a landmark embedding derived by measurement.

The fit stage compares Face Mesh's points with the head model's, so the model must say which
surface point each of Face Mesh's numbers is. For a head with no published embedding (the
stand-in, or a FLAME the user has no embedding file for) `derive_embedding` measures it:

1. render the neutral head (mean shape, no expression) at many known views: yaw, pitch, roll and
   the jaw's opening drawn evenly, the face about the size the crop stage gives it;
2. run Face Mesh on each render (its region from the head's own five points, as the mesh stage
   starts from the detector's);
3. back-project each of the 468 points onto the mesh: the orthographic ray through the point hits
   triangles; the front-most hit gives a face and barycentric coordinates;
4. per point, take the hits' rest-pose positions (a hit's face and barycentric coordinates move
   with the surface, so an open mouth's hit maps back onto the closed one) and keep the hit nearest
   their coordinate-wise median (a robust average that is still a point on the surface).

Held-out views (other angles) then measure the embedding's reprojection error: Face Mesh's points
against the embedded points projected with the known camera, in crop pixels. The file format is
vtfset/packs/embedding.py's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.heads.model import HeadModel, HeadModelError, LandmarkEmbedding
from vtfset.packs.embedding import N_POINTS, read_embedding, with_ids, write_embedding

PLAIN_SKIN = np.array([0.72, 0.55, 0.45])  # renders of a head with no albedo model of its own (FLAME)



@dataclass(frozen=True)
class DeriveConfig:
    views: int = 48  # renders the embedding is measured on
    held_out: int = 12  # further renders only its reprojection error is measured on
    seed: int = 0
    crop_size: int = 512
    # The crop's side over the span of the head's 68 landmarks: the crop stage's 1.25 x a detector
    # box, which reaches past the 68 points to the forehead.
    box_scale: float = 1.45
    yaw_deg: float = 30.0  # views are drawn uniformly in +- these
    pitch_deg: float = 20.0
    roll_deg: float = 10.0
    # The jaw's opening is drawn in [0, jaw_deg]. On the stand-in, open-mouth views made the fit's
    # jaw worse (Face Mesh's inner-lip points then hit the mouth cavity: +3 degrees of jaw bias at
    # 18 degrees), so the shipped embedding is measured with the mouth closed.
    jaw_deg: float = 0.0
    min_presence: float = 0.5  # a render Face Mesh finds no face on is left out


def _views(head: HeadModel, n: int, rng: np.random.Generator, config: DeriveConfig):
    """(pose, camera) pairs: random head angles and jaw openings, the face filling the crop as the
    crop stage frames it, a little off-centre."""
    # The face's width: the 68 landmarks' span, or, without them, the front half of the mesh's.
    if head.landmarks68 is not None:
        rest = head.landmarks68.locate(head.template[None])[0]
    else:
        rest = head.template[head.template[:, 2] > np.median(head.template[:, 2])]
    width = float(np.ptp(rest[:, 0]))
    from scipy.spatial.transform import Rotation  # scipy loads with the first derivation, not with vtfset

    for _ in range(n):
        angles = rng.uniform(-1, 1, 3) * [config.pitch_deg, config.yaw_deg, config.roll_deg]
        rotvec = Rotation.from_euler("xyz", angles, degrees=True).as_rotvec()
        scale = 2.0 / (config.box_scale * width) * rng.uniform(0.9, 1.1)
        shift = rng.uniform(-0.03, 0.03, 2) * width
        jaw = np.array([np.deg2rad(rng.uniform(0, config.jaw_deg)) if config.jaw_deg > 0 else 0.0, 0.0, 0.0])
        yield np.concatenate([rotvec, jaw]), np.array([scale, *(shift - rest[:, :2].mean(0))])


def _render_and_measure(head: HeadModel, albedo: np.ndarray, pose: np.ndarray, cam: np.ndarray,
                        renderer, mesh, size: int):
    """The posed neutral vertices, the view, and Face Mesh's points (continuous pixels) with the
    face presence, for one render."""
    from vtfset.face.mesh import Roi, roi_from_five, roi_from_landmarks
    from vtfset.heads.render import AMBIENT_LIGHT, crop_view

    vertices = head.vertices(np.zeros((1, 100)), np.zeros((1, 50)), pose[None])[0]
    view = crop_view(cam, size)
    rgb = renderer.render(vertices, albedo, AMBIENT_LIGHT * 0.8, view).rgb
    image = np.where(rgb.any(-1, keepdims=True), rgb, np.uint8(128))  # a grey background
    # As the mesh stage: the crop's centre square first (eyes levelled by the head's five points
    # when it has them; a FLAME loaded without a landmark file has none, and the views' roll is
    # small), then the region MediaPipe tracks from the points themselves (twice, so it settles).
    centre = ((size - 1) / 2, (size - 1) / 2)
    if head.landmarks5 is not None:
        five = view.project(head.landmarks5.locate(vertices[None])[0]) - 0.5  # OpenCV's pixel centres
        first = roi_from_five(five, centre, size * 1.2)
    else:
        first = Roi(centre[0], centre[1], size * 1.2, 0.0)
    points, presence = mesh.landmarks(image, first)
    for _ in range(2):
        points, presence = mesh.landmarks(image, roi_from_landmarks(points))
    return vertices, view, points[:, :2] + 0.5, presence


def back_project(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, view) -> tuple[np.ndarray, np.ndarray]:
    """For pixels P x 2 of an orthographic view: the front-most face each lands on (-1: none) and
    its barycentric coordinates there (P x 3)."""
    xy = view.project(vertices)  # V x 2
    tri = xy[faces]  # F x 2... x 3 corners
    depth = vertices[faces][..., 2].mean(1)  # the head's front is +z
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1 = b - a, c - a
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    ok = np.abs(det) > 1e-12
    face_index = np.full(len(points), -1)
    bary = np.zeros((len(points), 3))
    for i, p in enumerate(points):
        d = p - a
        u = np.where(ok, (d[:, 0] * v1[:, 1] - d[:, 1] * v1[:, 0]) / np.where(ok, det, 1), -1)
        v = np.where(ok, (v0[:, 0] * d[:, 1] - v0[:, 1] * d[:, 0]) / np.where(ok, det, 1), -1)
        inside = (u >= 0) & (v >= 0) & (u + v <= 1)
        if inside.any():
            hits = np.flatnonzero(inside)
            best = hits[np.argmax(depth[hits])]
            face_index[i] = best
            bary[i] = (1 - u[best] - v[best], u[best], v[best])
    return face_index, bary


def derive_embedding(head: HeadModel, albedo: np.ndarray, config: DeriveConfig = DeriveConfig(),
                     progress=None) -> tuple[LandmarkEmbedding, dict]:
    """Measure Face Mesh's embedding on `head` (see the module's steps); returns it and its figures."""
    from vtfset.face.mesh import FaceMesh
    from vtfset.heads.render import HeadRenderer  # pyrender: loaded only to derive

    rng = np.random.default_rng(config.seed)
    rest = head.template
    hits: list[list[np.ndarray]] = [[] for _ in range(N_POINTS)]
    choices: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(N_POINTS)]
    mesh = FaceMesh(1)
    used = 0
    with HeadRenderer(head.faces) as renderer:
        views = list(_views(head, config.views + config.held_out, rng, config))
        for k, (pose, cam) in enumerate(views[:config.views]):
            vertices, view, points, presence = _render_and_measure(head, albedo, pose, cam, renderer, mesh,
                                                                   config.crop_size)
            if presence < config.min_presence:
                continue
            used += 1
            face_index, bary = back_project(points, vertices, head.faces, view)
            for i in np.flatnonzero(face_index >= 0):
                hits[i].append(bary[i] @ rest[head.faces[face_index[i]]])
                choices[i].append((int(face_index[i]), bary[i]))
            if progress:
                progress(k + 1, config.views)
        missing = [i for i in range(N_POINTS) if not hits[i]]
        if missing:
            raise HeadModelError(f"{head.name}: Face Mesh points {missing[:10]} never landed on the head in "
                                 f"{used} usable renders of {config.views}")
        face_index = np.empty(N_POINTS, np.int64)
        bary = np.empty((N_POINTS, 3))
        for i in range(N_POINTS):
            positions = np.asarray(hits[i])
            best = int(np.argmin(np.linalg.norm(positions - np.median(positions, 0), axis=1)))
            face_index[i], bary[i] = choices[i][best]
        embedding = with_ids(LandmarkEmbedding.on_faces(head.faces, face_index, bary), np.arange(N_POINTS))
        errors = []
        for pose, cam in views[config.views:]:
            vertices, view, points, presence = _render_and_measure(head, albedo, pose, cam, renderer, mesh,
                                                                   config.crop_size)
            if presence >= config.min_presence:
                errors.append(np.linalg.norm(view.project(embedding.locate(vertices[None])[0]) - points, axis=1))
    errors_px = np.concatenate(errors) if errors else np.zeros(0)
    figures = {"views": config.views, "usable_views": used, "held_out_views": len(errors),
               "hits_per_point_median": int(np.median([len(h) for h in hits])),
               "held_out_error_px": {"median": round(float(np.median(errors_px)), 3) if errors else None,
                                     "p95": round(float(np.percentile(errors_px, 95)), 3) if errors else None},
               "crop_size": config.crop_size, "seed": config.seed}
    return embedding, figures




def embed_pack(ref: str | Path, config: DeriveConfig = DeriveConfig(), source: Path | None = None,
               progress=None) -> tuple[Path, dict]:
    """Give a model pack its Face Mesh embedding: measured on its head (stand-in or FLAME), or read
    from `source` (a published embedding file, checked against the head), then written into the pack
    folder and named in its pack.toml with its sha256. Returns the file and the figures."""
    from vtfset.packs import MESH_EMBEDDING, load_pack, pack_albedo, pack_head, write_pack

    pack = load_pack(ref)
    head = pack_head(pack)
    if source is not None:
        embedding = read_embedding(Path(source), head.faces)
        figures = {"source": Path(source).name, "points": len(embedding)}
        face_index, barycentric = _faces_of(embedding, head.faces)
    else:
        colours = pack_albedo(pack)
        albedo = (colours(np.zeros((1, 50)))[0] if colours is not None
                  else np.broadcast_to(PLAIN_SKIN, (head.n_vertices, 3)))
        embedding, figures = derive_embedding(head, albedo, config, progress)
        face_index, barycentric = _faces_of(embedding, head.faces)
    name = f"{MESH_EMBEDDING}.npz"
    write_embedding(pack.root / name, face_index, barycentric, embedding.point_ids, figures)
    files = {role: path.relative_to(pack.root).as_posix() for role, (path, _) in pack.files.items()}
    files[MESH_EMBEDDING] = name
    write_pack(pack.root, pack.kind, pack.name, pack.version, files, pack.framing)
    return pack.root / name, figures


def _faces_of(embedding: LandmarkEmbedding, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back from vertex weights to (face, barycentric) for an embedding made `on_faces`."""
    lookup = {tuple(f): i for i, f in enumerate(np.asarray(faces).tolist())}
    face_index = np.array([lookup[tuple(row)] for row in embedding.vertex_index.tolist()], np.int64)
    return face_index, embedding.weights
