"""A head's face regions for the vertex metrics (vtfset/trainer/vertex_metrics.py): the lip
vertices (LVE), the upper face (FDD) and the inner lips' midpoints (MOD).

The stand-in head defines its own (`standin_regions`), from its iBUG-68 landmarks on the template. A
FLAME head takes them from FLAME's region masks (`FLAME_masks.pkl` from the FLAME download;
`flame_regions`): the lips are its `lips` mask, the upper face its `forehead` and `eye_region`
masks. Each pack kind says which rule its head follows (vtfset/packs/).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtfset.heads.layout import JAW_ROTATION, N_EXPRESSION, N_POSE, N_SHAPE
from vtfset.heads.model import HeadModel

LIP_MARGIN_M = 0.004  # lip vertices: within this of the outer lip contour's box
OPEN_JAW_RAD = 0.25  # how far the jaw is opened to tell the upper inner lip from the lower
# FLAME_masks.pkl's regions (FLAME 2020 download): what each metric reads.
FLAME_LIPS = ("lips",)
FLAME_UPPER_FACE = ("forehead", "eye_region")
# The inner lips' midpoints, upper then lower: iBUG-68 points 62 and 66, Face Mesh points 13 and 14.
IBUG_INNER_LIPS = (62, 66)
MESH_INNER_LIPS = (13, 14)
INNER_LIP_VERTICES = 3  # each midpoint is the mean of its nearest vertices


class RegionError(ValueError):
    """A region masks file that cannot give the metrics their vertices; the message names the file."""


@dataclass(frozen=True)
class FaceRegions:
    lips: np.ndarray  # vertex indices
    upper_face: np.ndarray  # vertex indices: forehead, brows, eyelids
    upper_lip: np.ndarray  # vertex indices whose mean is the upper inner lip's midpoint
    lower_lip: np.ndarray


def standin_regions(head: HeadModel, part: np.ndarray, skin: int = 0) -> FaceRegions:
    """The stand-in's regions from its iBUG-68 landmarks on the template: the lips are the skin
    vertices in the outer lip contour's box (points 48-59) widened by LIP_MARGIN_M; the upper face
    the skin in front of the ears above the nose's middle (point 29) and between the eyes' outer
    corners' width; the inner lips' midpoints (62, 66) are their three nearest vertices each."""
    template = head.template
    marks = head.landmarks68.locate(template[None])[0]
    outer = marks[48:60]
    lo, hi = outer.min(0) - LIP_MARGIN_M, outer.max(0) + LIP_MARGIN_M
    is_skin = part == skin
    front = template[:, 2] > outer[:, 2].min() - 0.03
    lips = np.flatnonzero(is_skin & front & (template[:, 0] >= lo[0]) & (template[:, 0] <= hi[0])
                          & (template[:, 1] >= lo[1]) & (template[:, 1] <= hi[1]))
    eye_width = np.abs(marks[[36, 45], 0]).max()
    upper = np.flatnonzero(is_skin & (template[:, 1] > marks[29, 1]) & (np.abs(template[:, 0]) <= eye_width)
                           & (template[:, 2] > marks[[36, 45], 2].min() - 0.02))

    upper_lip, lower_lip = _inner_lips(head, is_skin)
    return FaceRegions(lips=lips, upper_face=upper, upper_lip=upper_lip, lower_lip=lower_lip)


def _inner_lips(head: HeadModel, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices (among `allowed`) nearest the upper and the lower inner lip's midpoints, from the
    head's iBUG-68 points or else its Face Mesh embedding. The template's lips meet, so the points
    are found with the jaw open, where the upper and the lower lip are apart."""
    pose = np.zeros((1, N_POSE))
    pose[0, JAW_ROTATION.start] = OPEN_JAW_RAD
    opened = head.vertices(np.zeros((1, N_SHAPE)), np.zeros((1, N_EXPRESSION)), pose)[0]
    if head.landmarks68 is not None:
        points = head.landmarks68.locate(opened[None])[0][list(IBUG_INNER_LIPS)]
    elif head.landmarks_mesh is not None and (mesh := head.landmarks_mesh.grouped_by_id(
            [[p] for p in MESH_INNER_LIPS])) is not None:
        points = mesh.locate(opened[None])[0]
    else:
        raise RegionError(f"{head.name}: the mouth opening needs the inner lips' points: iBUG-68 landmarks "
                          "(DECA's landmark file in the pack) or a Face Mesh embedding with points 13 and 14")
    candidates = np.where(allowed[:, None], opened, np.inf)
    return tuple(np.argsort(np.linalg.norm(candidates - p, axis=1))[:INNER_LIP_VERTICES] for p in points)


def read_flame_masks(path: Path) -> dict[str, np.ndarray]:
    """FLAME's region masks (FLAME_masks.pkl: a pickled dict of region name -> vertex indices), read
    as data: no code a pickle names is run."""
    from vtfset.heads import safe_pickle

    try:
        with open(path, "rb") as f:
            content = safe_pickle.load(f, path)
    except OSError as e:
        raise RegionError(f"{path}: cannot read the region masks ({e.strerror or e})") from None
    except safe_pickle.UnsafePickleError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged pickle fails in many ways; one message for all
        raise RegionError(f"{path}: not a readable FLAME_masks.pkl ({type(e).__name__}: {e})") from None
    if not isinstance(content, dict):
        raise RegionError(f"{path}: expected a pickled dict of region name -> vertex indices, found a "
                          f"{type(content).__name__}")
    masks = {}
    for name, value in content.items():
        try:
            masks[str(name)] = np.asarray(safe_pickle.plain_array(value))
        except TypeError as e:
            raise RegionError(f"{path}: region {name!r} holds {e}") from None
    return masks


def flame_regions(head: HeadModel, masks: dict[str, np.ndarray], path: Path | str = "region masks") -> FaceRegions:
    """The metrics' regions on a FLAME head from FLAME_masks.pkl's regions (FLAME_LIPS and
    FLAME_UPPER_FACE), each checked to be vertex indices of this head."""

    def region(names: tuple[str, ...]) -> np.ndarray:
        parts = []
        for name in names:
            if name not in masks:
                raise RegionError(f"{path}: region {name!r} is missing (found {', '.join(sorted(masks)) or 'none'})")
            idx = masks[name]
            if (idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer)
                    or idx.min() < 0 or idx.max() >= head.n_vertices):
                raise RegionError(f"{path}: region {name!r} is not a list of vertex indices of {head.name} "
                                  f"({head.n_vertices} vertices): dtype {idx.dtype}, shape {idx.shape}")
            parts.append(idx.astype(np.int64))
        return np.unique(np.concatenate(parts))

    lips = region(FLAME_LIPS)
    allowed = np.zeros(head.n_vertices, dtype=bool)
    allowed[lips] = True
    upper_lip, lower_lip = _inner_lips(head, allowed)
    return FaceRegions(lips=lips, upper_face=region(FLAME_UPPER_FACE), upper_lip=upper_lip, lower_lip=lower_lip)

