"""The one head-model interface every part of vtfset uses.

A HeadModel turns FLAME-layout parameters (shape 100, expression 50, pose 6)
into mesh vertices, and carries what the rest of the pipeline needs around the
mesh: faces, optional UVs, landmark embeddings. FLAME (`load_flame`) and the
project's procedural stand-in head both produce one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from vtfset.heads import lbs
from vtfset.heads.layout import (
    FLAME_PARENTS,
    GLOBAL_ROTATION,
    JAW_ROTATION,
    N_EXPRESSION,
    N_JOINTS,
    N_POSE,
    N_POSE_FEATURES,
    N_SHAPE,
    Joint,
)

if TYPE_CHECKING:
    import torch


class HeadModelError(ValueError):
    """A head model's arrays or parameters do not have the expected layout."""


@dataclass(frozen=True, eq=False)
class LandmarkEmbedding:
    """Landmarks as fixed weighted sums of mesh vertices: L landmarks, K vertices each.

    A landmark on the surface is a barycentric point of one face (K = 3); one
    derived from several others, like an eye centre from the eye contour,
    combines more vertices. Storing vertex weights covers both exactly.
    """

    vertex_index: np.ndarray  # L x K, int
    weights: np.ndarray  # L x K, each row sums to 1
    # The detector's numbers of the points these rows stand for (e.g. Face Mesh's 0..467), for an
    # embedding of only some of a detector's points; None: row i is point i.
    point_ids: np.ndarray | None = None

    @classmethod
    def on_faces(
        cls, faces: np.ndarray, face_index: np.ndarray, barycentric: np.ndarray
    ) -> LandmarkEmbedding:
        """Landmarks at barycentric coordinates (L x 3) inside faces face_index (L) of faces (F x 3)."""
        face_index = np.asarray(face_index, dtype=np.int64)
        barycentric = np.asarray(barycentric, dtype=np.float64)
        if face_index.ndim != 1 or barycentric.shape != (len(face_index), 3):
            raise HeadModelError(
                f"landmarks need L face indices and L x 3 barycentric coordinates, "
                f"got {face_index.shape} and {barycentric.shape}"
            )
        if face_index.size and (face_index.min() < 0 or face_index.max() >= len(faces)):
            raise HeadModelError(
                f"landmark face indices must lie in [0, {len(faces)}), got up to {face_index.max()}"
            )
        return cls(vertex_index=np.asarray(faces, dtype=np.int64)[face_index], weights=barycentric)

    def averaged(self, groups: Sequence[Sequence[int]]) -> LandmarkEmbedding:
        """New landmarks, each the mean of a group of these (e.g. 68 points to 5)."""
        width = max(len(group) for group in groups) * self.vertex_index.shape[1]
        index = np.zeros((len(groups), width), dtype=np.int64)
        weights = np.zeros((len(groups), width))
        for row, group in enumerate(groups):
            members = list(group)
            # Unused trailing slots keep weight 0 on vertex 0, which adds nothing.
            flat_index = self.vertex_index[members].ravel()
            index[row, : flat_index.size] = flat_index
            weights[row, : flat_index.size] = self.weights[members].ravel() / len(members)
        return LandmarkEmbedding(vertex_index=index, weights=weights)

    def grouped_by_id(self, groups: Sequence[Sequence[int]]) -> LandmarkEmbedding | None:
        """`averaged` with groups of the detector's point numbers (`point_ids`), each group using
        the members this embedding holds; None when a group has none of them."""
        ids = self.point_ids if self.point_ids is not None else np.arange(len(self))
        row_of = {int(point): row for row, point in enumerate(np.asarray(ids).tolist())}
        rows = [[row_of[p] for p in group if p in row_of] for group in groups]
        return self.averaged(rows) if all(rows) else None

    def __len__(self) -> int:
        return len(self.vertex_index)

    def locate(self, vertices: np.ndarray) -> np.ndarray:
        """Landmark positions, N x L x 3, on vertices N x V x 3."""
        return (vertices[:, self.vertex_index] * self.weights[..., None]).sum(-2)

    def locate_torch(self, vertices: torch.Tensor) -> torch.Tensor:
        """As `locate`, for a torch tensor (differentiable in the vertices)."""
        import torch

        index = torch.as_tensor(self.vertex_index, device=vertices.device)
        weights = torch.as_tensor(self.weights, dtype=vertices.dtype, device=vertices.device)
        return (vertices[:, index] * weights[..., None]).sum(-2)


@dataclass(frozen=True, eq=False)
class UVMap:
    """Texture coordinates: UV faces parallel to the mesh faces, so seams can split a vertex."""

    coords: np.ndarray  # T x 2, in [0, 1], u to the right and v up (as in OBJ files)
    faces: np.ndarray  # F x 3 indices into coords, row f belongs to mesh face f


@dataclass(frozen=True, eq=False)
class HeadModel:
    """A linear-blend-skinned head in FLAME's parameter layout.

    V vertices, F faces, FLAME's five joints (root, neck, jaw, eyes). Neck and
    eyes stay at rest: the pose parameters drive the root (global rotation) and
    the jaw. The arrays are treated as read-only once the model is built.
    """

    name: str
    template: np.ndarray  # V x 3, the mean head at rest
    shape_basis: np.ndarray  # V x 3 x N_SHAPE
    expression_basis: np.ndarray  # V x 3 x N_EXPRESSION
    pose_correctives: np.ndarray | None  # V x 3 x N_POSE_FEATURES, or None
    joint_regressor: np.ndarray  # N_JOINTS x V, dense
    skinning_weights: np.ndarray  # V x N_JOINTS
    parents: tuple[int, ...]  # parents[j] < j; the root's parent is -1
    faces: np.ndarray  # F x 3 vertex indices
    uv: UVMap | None = None
    landmarks5: LandmarkEmbedding | None = None  # RetinaFace's points, layout.FIVE_POINT_NAMES
    landmarks68: LandmarkEmbedding | None = None  # iBUG 68 points
    landmarks_mesh: LandmarkEmbedding | None = None  # MediaPipe Face Mesh's 468 points (vtfset.fit)
    _torch_arrays: dict[tuple[Any, Any], lbs.SkinningArrays] = field(
        default_factory=dict, init=False, repr=False
    )

    def __post_init__(self) -> None:
        n_vertices = len(self.template)
        expected = {
            "template": (self.template, (n_vertices, 3)),
            "shape_basis": (self.shape_basis, (n_vertices, 3, N_SHAPE)),
            "expression_basis": (self.expression_basis, (n_vertices, 3, N_EXPRESSION)),
            "joint_regressor": (self.joint_regressor, (N_JOINTS, n_vertices)),
            "skinning_weights": (self.skinning_weights, (n_vertices, N_JOINTS)),
        }
        if self.pose_correctives is not None:
            expected["pose_correctives"] = (self.pose_correctives, (n_vertices, 3, N_POSE_FEATURES))
        for key, (array, shape) in expected.items():
            if np.shape(array) != shape:
                raise HeadModelError(f"{self.name}: {key} has shape {np.shape(array)}, expected {shape}")
        if np.ndim(self.faces) != 2 or np.shape(self.faces)[1] != 3:
            raise HeadModelError(f"{self.name}: faces has shape {np.shape(self.faces)}, expected F x 3")
        if np.size(self.faces) and not 0 <= np.min(self.faces) <= np.max(self.faces) < n_vertices:
            raise HeadModelError(f"{self.name}: faces must index vertices 0 to {n_vertices - 1}")
        if len(self.parents) != N_JOINTS or self.parents[Joint.ROOT] != -1:
            raise HeadModelError(
                f"{self.name}: parents {self.parents} must list {N_JOINTS} joints, root first (-1)"
            )
        if any(not 0 <= parent < joint for joint, parent in enumerate(self.parents) if joint != Joint.ROOT):
            raise HeadModelError(
                f"{self.name}: parents {self.parents} must name an earlier joint for each joint"
            )
        if self.uv is not None and np.shape(self.uv.faces) != np.shape(self.faces):
            raise HeadModelError(
                f"{self.name}: uv faces have shape {np.shape(self.uv.faces)}, expected {np.shape(self.faces)}"
            )

    @property
    def n_vertices(self) -> int:
        return len(self.template)

    def vertices(self, shape: np.ndarray, exp: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Posed vertices N x V x 3 (float64) for shape N x 100, exp N x 50, pose N x 6."""
        shape, exp, pose = (np.asarray(a, dtype=np.float64) for a in (shape, exp, pose))
        self._check_parameters(shape, exp, pose)
        return lbs.skin(
            np, self._numpy_arrays, self.parents, np.concatenate([shape, exp], 1), _joint_rotvecs(np, pose)
        )

    def vertices_torch(self, shape: torch.Tensor, exp: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """As `vertices`, in torch: the dtype and device of `shape`, differentiable in all three."""
        import torch

        self._check_parameters(shape, exp, pose)
        key = (shape.dtype, shape.device)
        if key not in self._torch_arrays:  # convert the constants once per dtype and device

            def as_tensor(array: np.ndarray | None) -> torch.Tensor | None:
                return (
                    None if array is None else torch.as_tensor(array, dtype=shape.dtype, device=shape.device)
                )

            arrays = self._numpy_arrays
            self._torch_arrays[key] = lbs.SkinningArrays(
                **{item.name: as_tensor(getattr(arrays, item.name)) for item in fields(arrays)}
            )
        coefficients = torch.cat([shape, exp], 1)
        return lbs.skin(
            torch, self._torch_arrays[key], self.parents, coefficients, _joint_rotvecs(torch, pose)
        )

    def subset_poser(self, indices: np.ndarray) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """A function (shape, exp, pose) -> N x len(indices) x 3 posing only those vertices, as
        `vertices` poses them (the joints still come from the whole shaped mesh, through the joint
        regressor folded into the blend basis once). Metrics that read a few hundred lip and brow
        vertices then skip skinning the rest of the mesh.

        With FLAME's tree (neck under the root, jaw and eyes under the neck) and its 6-value pose,
        the neck and eyes stay at rest, so skinning has two transforms, not one blended 3 x 3 per
        vertex: the root's rigid motion, which every joint but the jaw follows, and the jaw's (see
        vtfset.fit.rig). A vertex is its rigid and its jaw weight's mix of the two: two N x 3 x 3
        products instead of N x U blended rotations (2-3x faster on the vertex metrics' 338
        vertices). A zero shape, as the metrics pose, skips the shape half of the blend basis."""
        idx = np.asarray(indices, dtype=np.int64)
        arrays = self._numpy_arrays
        k, v = arrays.blend_basis.shape[0], self.n_vertices
        basis = arrays.blend_basis.reshape(k, v, 3)
        joint_basis = np.einsum("jv,kvc->kjc", arrays.joint_regressor, basis).reshape(k, -1)
        rest_joints = arrays.joint_regressor @ arrays.template
        sub_basis = basis[:, idx].reshape(k, -1)
        sub_template = arrays.template[idx]
        sub_pose_basis = (None if arrays.pose_basis is None
                          else arrays.pose_basis.reshape(-1, v, 3)[:, idx].reshape(arrays.pose_basis.shape[0], -1))
        sub_weights = arrays.skinning_weights[idx]
        flame_tree = tuple(self.parents) == FLAME_PARENTS
        jaw_weight = sub_weights[:, Joint.JAW, None]
        rigid_weight = sub_weights.sum(1, keepdims=True) - jaw_weight
        jawed = _as_slice_if_a_run(np.flatnonzero(jaw_weight[:, 0]))
        partly_rigid = _as_slice_if_a_run(np.flatnonzero(rigid_weight[:, 0] != 1))

        def pose_subset(shape: np.ndarray, exp: np.ndarray, pose: np.ndarray) -> np.ndarray:
            shape, exp, pose = (np.asarray(a, dtype=np.float64) for a in (shape, exp, pose))
            self._check_parameters(shape, exp, pose)
            n = len(exp)
            if shape.any():
                coefficients, rows = np.concatenate([shape, exp], 1), slice(None)
            else:
                coefficients, rows = exp, slice(N_SHAPE, None)
            joints = rest_joints + (coefficients @ joint_basis[rows]).reshape(n, -1, 3)
            shaped = sub_template + (coefficients @ sub_basis[rows]).reshape(n, len(idx), 3)
            rotvecs = _joint_rotvecs(np, pose)
            if not flame_tree:
                rotations, offsets, posed = lbs.blend_transforms(np, shaped, joints, rotvecs, self.parents,
                                                                 sub_weights, sub_pose_basis)
                return np.einsum("nvij,nvj->nvi", rotations, posed) + offsets
            # No head rotation in any frame (the metrics pose none): the root's rotation is exactly
            # the identity (Rodrigues' formula at zero), and so is everything it multiplies, to
            # the bit; it is not computed, and the rigid part is the vertices themselves.
            turned = bool(pose[:, GLOBAL_ROTATION].any())
            if sub_pose_basis is not None:  # the correctives read every joint but the root
                rotations = lbs.rotation_matrices(np, rotvecs)
                features = (rotations[:, 1:] - np.eye(3)).reshape(n, -1)
                shaped = shaped + (features @ sub_pose_basis).reshape(n, len(idx), 3)
                root, jaw_local = rotations[:, Joint.ROOT], rotations[:, Joint.JAW]
            elif turned:  # the two joints that move, each rotation the same as among all five
                root, jaw_local = lbs.rotation_matrices(np, rotvecs[:, [Joint.ROOT, Joint.JAW]]).transpose(1, 0, 2, 3)
            else:
                root, jaw_local = None, lbs.rotation_matrices(np, rotvecs[:, Joint.JAW])
            root_joint, jaw_joint = joints[:, Joint.ROOT, :, None], joints[:, Joint.JAW, :, None]
            # Offsets o = posed joint - G rest joint, as lbs.blend_transforms' (its posed jaw joint
            # is root_joint + R (jaw_joint - root_joint), the neck being at rest).
            if turned:
                jaw = root @ jaw_local
                root_offset = (root_joint - root @ root_joint)[..., 0]
                jaw_offset = (root_joint + root @ (jaw_joint - root_joint) - jaw @ jaw_joint)[..., 0]
            else:
                jaw = jaw_local
                jaw_offset = (root_joint + (jaw_joint - root_joint) - jaw @ jaw_joint)[..., 0]
            # Only the vertices the jaw moves get its transform, and only those not wholly rigid
            # are weighted: for the others the jaw's share would add exactly 0 and a weight of 1
            # change nothing.
            jaw_part = jaw_weight[jawed] * (shaped[:, jawed] @ jaw.transpose(0, 2, 1) + jaw_offset[:, None])
            out = shaped @ root.transpose(0, 2, 1) + root_offset[:, None] if turned else shaped
            out[:, partly_rigid] *= rigid_weight[partly_rigid]
            out[:, jawed] += jaw_part
            return out

        return pose_subset

    @cached_property
    def _numpy_arrays(self) -> lbs.SkinningArrays:
        n_vertices = self.n_vertices
        blend = np.concatenate([self.shape_basis, self.expression_basis], axis=2)
        pose_basis = None
        if self.pose_correctives is not None:
            pose_basis = (
                np.asarray(self.pose_correctives, dtype=np.float64).reshape(3 * n_vertices, -1).T.copy()
            )
        return lbs.SkinningArrays(
            template=np.asarray(self.template, dtype=np.float64),
            blend_basis=blend.astype(np.float64).reshape(3 * n_vertices, -1).T.copy(),
            pose_basis=pose_basis,
            joint_regressor=np.asarray(self.joint_regressor, dtype=np.float64),
            skinning_weights=np.asarray(self.skinning_weights, dtype=np.float64),
        )

    def _check_parameters(self, shape: Any, exp: Any, pose: Any) -> None:
        n = shape.shape[0] if shape.ndim == 2 else None
        for label, array, width in (
            ("shape", shape, N_SHAPE),
            ("exp", exp, N_EXPRESSION),
            ("pose", pose, N_POSE),
        ):
            if array.ndim != 2 or array.shape[1] != width or array.shape[0] != n:
                raise HeadModelError(
                    f"{label} must be N x {width}, with the same N for shape, exp and pose; "
                    f"got {tuple(array.shape)}"
                )


def _as_slice_if_a_run(indices: np.ndarray) -> np.ndarray | slice:
    """Consecutive indices as a slice, which numpy reads and writes in place (a view) instead of
    gathering a copy and scattering it back: the same values, cheaper."""
    if len(indices) and indices[-1] - indices[0] + 1 == len(indices):
        return slice(int(indices[0]), int(indices[-1]) + 1)
    return indices


def _joint_rotvecs(xp: Any, pose: Any) -> Any:
    """N x 6 pose to N x N_JOINTS x 3 axis-angle rotations, neck and eyes at rest."""
    rest = xp.zeros_like(pose[:, GLOBAL_ROTATION])
    rotvecs = [rest] * N_JOINTS
    rotvecs[Joint.ROOT] = pose[:, GLOBAL_ROTATION]
    rotvecs[Joint.JAW] = pose[:, JAW_ROTATION]
    return xp.stack(rotvecs, 1)
