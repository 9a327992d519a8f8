"""The Face Mesh embedding file of a model pack (its `mesh_embedding` role): where each of Face
Mesh's 468 points sits on the pack's head, as a face and barycentric coordinates.

vtfset writes an uncompressed npz with `point_ids` (L, Face Mesh's numbers), `face_index` (L) and
`barycentric` (L x 3), plus the derivation's figures (vtfset/fit/embedding.py measures them). The
FLAME-to-MediaPipe embedding published with the metrical tracker (`mediapipe_landmark_embedding.npz`:
`lmk_face_idx`, `lmk_b_coords`, `landmark_indices`, 105 points) is read too (docs/deca.md).
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from vtfset.atomic import MB, UnreadableFile, read_bounded
from vtfset.heads.model import HeadModelError, LandmarkEmbedding

N_POINTS = 468
# Fewer points give the fit fewer equations (two per point) than a frame has unknowns (jaw 3,
# expression 50, rotation 3, camera 3): a 1-point embedding "fitted" to 0.27 px and shipped.
MIN_POINTS = 30
FILE_LIMIT = 16 * MB  # an embedding is a few tens of KB; a member over this is no embedding (a zip bomb)
# Keys of the two file formats.
VTFSET_KEYS = ("point_ids", "face_index", "barycentric")
PUBLISHED_KEYS = ("landmark_indices", "lmk_face_idx", "lmk_b_coords")


class EmbeddingError(ValueError):
    """An embedding file that does not hold what it should; the message names the file and key."""


def with_ids(embedding: LandmarkEmbedding, ids: np.ndarray) -> LandmarkEmbedding:
    return LandmarkEmbedding(embedding.vertex_index, embedding.weights, np.asarray(ids, np.int64))


def write_embedding(path: Path, face_index: np.ndarray, barycentric: np.ndarray, point_ids: np.ndarray,
                    figures: dict) -> Path:
    """The vtfset format, byte-reproducible (the dataset's npz writer: fixed entry order and date)."""
    from vtfset.dataset.format import encode_npz

    arrays = {"point_ids": np.asarray(point_ids, np.int32), "face_index": np.asarray(face_index, np.int32),
              "barycentric": np.asarray(barycentric, np.float64),
              "figures": np.frombuffer(json.dumps(figures, sort_keys=True).encode(), np.uint8)}
    path.write_bytes(encode_npz(arrays))
    return path


def read_embedding(path: Path, faces: np.ndarray) -> LandmarkEmbedding:
    """A Face Mesh embedding file in either format, checked against the head's faces."""
    arrays = _members(path)
    for keys in (VTFSET_KEYS, PUBLISHED_KEYS):
        if all(k in arrays for k in keys):
            ids, face_index, bary = (arrays[k] for k in keys)
            break
    else:
        raise EmbeddingError(f"{path}: expected arrays {', '.join(VTFSET_KEYS)} (vtfset) or "
                             f"{', '.join(PUBLISHED_KEYS)} (the published FLAME-MediaPipe embedding); "
                             f"it has {', '.join(sorted(arrays)) or 'none'}")
    for key, array, kind in ((keys[0], ids, np.integer), (keys[1], face_index, np.integer), (keys[2], bary, np.floating)):
        if not np.issubdtype(array.dtype, kind):
            raise EmbeddingError(f"{path}: {key} holds {array.dtype} values, expected "
                                 f"{'whole numbers' if kind is np.integer else 'real numbers'}")
    ids, face_index = np.asarray(ids).reshape(-1), np.asarray(face_index).reshape(-1)
    if bary.size != 3 * len(face_index):
        raise EmbeddingError(f"{path}: {len(face_index)} faces and {bary.size} barycentric values: expected 3 per face")
    bary = np.asarray(bary, np.float64).reshape(len(face_index), 3) if len(face_index) else np.zeros((0, 3))
    if len(ids) != len(face_index) or bary.shape[1:] != (3,):
        raise EmbeddingError(f"{path}: {len(ids)} point ids, {len(face_index)} faces and barycentric "
                             f"{bary.shape}: expected L, L and L x 3")
    if len(ids) < MIN_POINTS:
        raise EmbeddingError(f"{path}: {len(ids)} points, expected at least {MIN_POINTS} of Face Mesh's {N_POINTS}")
    if ids.min() < 0 or ids.max() >= N_POINTS or len(set(ids.tolist())) != len(ids):
        raise EmbeddingError(f"{path}: point ids must be distinct Face Mesh numbers in [0, {N_POINTS})")
    if not np.all(np.isfinite(bary)) or np.abs(bary.sum(1) - 1).max() > 1e-3 or (bary < -1e-6).any():
        raise EmbeddingError(f"{path}: barycentric rows must be finite, at least 0 and sum to 1 (a point inside "
                             "its triangle)")
    try:
        embedding = LandmarkEmbedding.on_faces(faces, face_index, bary)
    except HeadModelError as e:
        raise EmbeddingError(f"{path}: {e}") from None
    return with_ids(embedding, ids)


def _members(path: Path) -> dict[str, np.ndarray]:
    """The npz's arrays, read with caps: the file and each member's declared size at most
    FILE_LIMIT (zipfile reads no more than a member declares), no pickles."""
    try:
        data = read_bounded(Path(path), FILE_LIMIT)
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            big = [m.filename for m in archive.infolist() if m.file_size > FILE_LIMIT]
        if big:
            raise EmbeddingError(f"{path}: member {big[0]} unpacks to over {FILE_LIMIT // MB} MB: not an embedding")
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (UnreadableFile, OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        if isinstance(e, EmbeddingError):
            raise
        raise EmbeddingError(f"{path}: not an npz embedding file ({e})") from None

