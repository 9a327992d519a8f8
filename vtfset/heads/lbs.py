"""Linear blend skinning with pose correctives, FLAME-style.

The steps, for a batch of N parameter sets:
1. shaped = template + shape and expression blendshapes;
2. joints = joint_regressor @ shaped (joints follow the identity and expression);
3. per-joint rotations from axis-angle (Rodrigues);
4. posed = shaped + pose correctives driven by (R - I) of the non-root joints;
5. each joint's world transform along the kinematic tree, re-expressed so that
   it moves the rest-pose mesh;
6. every vertex moves by the skinning-weighted blend of those transforms.

`xp` is numpy or torch (see `_xp`); all arrays passed in must belong to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Any

# Below this squared angle, sin(a)/a and (1-cos a)/a^2 are taken from their
# Taylor series: the direct formulas divide by ~0 and lose precision.
_SMALL_ANGLE_SQUARED = 1e-8


@dataclass(frozen=True)
class SkinningArrays:
    """A head model's constants flattened for matrix products (V vertices, J joints, K coefficients)."""

    template: Any  # V x 3
    blend_basis: Any  # K x 3V: shape then expression components
    pose_basis: Any | None  # 9(J-1) x 3V, or None for a model without correctives
    joint_regressor: Any  # J x V
    skinning_weights: Any  # V x J


def rotation_matrices(xp: ModuleType, rotvec: Any) -> Any:
    """Axis-angle vectors (... x 3) to rotation matrices (... x 3 x 3), by Rodrigues' formula.

    R = I + sin(a)/a [r]x + (1 - cos a)/a^2 [r]x^2 with a = |r|, written in terms
    of r itself so that a zero rotation needs no axis.
    """
    x, y, z = rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]
    zero = xp.zeros_like(x)
    cross = xp.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1)
    cross = cross.reshape(tuple(rotvec.shape[:-1]) + (3, 3))

    angle2 = (rotvec * rotvec).sum(-1)[..., None, None]
    small = angle2 < _SMALL_ANGLE_SQUARED
    # Feeding 1 instead of ~0 to the unused branch keeps its gradient finite.
    safe_angle2 = xp.where(small, xp.ones_like(angle2), angle2)
    angle = xp.sqrt(safe_angle2)
    sin_term = xp.where(small, 1 - angle2 / 6, xp.sin(angle) / angle)
    cos_term = xp.where(small, 0.5 - angle2 / 24, (1 - xp.cos(angle)) / safe_angle2)

    identity = xp.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return identity + sin_term * cross + cos_term * (cross @ cross)


def skin(
    xp: ModuleType,
    arrays: SkinningArrays,
    parents: tuple[int, ...],
    coefficients: Any,
    rotvecs: Any,
) -> Any:
    """Posed vertices, N x V x 3.

    coefficients: N x K blendshape weights (shape then expression);
    rotvecs: N x J x 3 axis-angle rotation of every joint.
    parents[j] < j for every non-root joint, parents[0] is the root's -1.
    """
    n = coefficients.shape[0]
    n_vertices = arrays.template.shape[0]
    shaped = arrays.template + (coefficients @ arrays.blend_basis).reshape(n, n_vertices, 3)
    joints = arrays.joint_regressor @ shaped
    rotations, offsets, posed = blend_transforms(xp, shaped, joints, rotvecs, parents, arrays.skinning_weights,
                                                 arrays.pose_basis)
    return (rotations @ posed[..., None])[..., 0] + offsets


def blend_transforms(xp: ModuleType, shaped: Any, joints: Any, rotvecs: Any, parents: tuple[int, ...],
                     skinning_weights: Any, pose_basis: Any | None) -> tuple[Any, Any, Any]:
    """Steps 3-5 for vertices already shaped (N x V x 3) with their rest joints (N x J x 3): each
    vertex's blended rotation (N x V x 3 x 3) and offset (N x V x 3), and the vertices with their
    pose correctives; the posed vertex is rotation @ vertex + offset.

    Split from `skin` so that a subset of the vertices (the landmark fit's) can be posed exactly as
    the whole mesh is, with the joints regressed from the whole mesh beforehand.
    """
    n, n_vertices = shaped.shape[0], shaped.shape[1]
    n_joints = len(parents)
    rotations = rotation_matrices(xp, rotvecs)

    posed = shaped
    if pose_basis is not None:
        identity = xp.eye(3, dtype=rotations.dtype, device=rotations.device)
        features = (rotations[:, 1:] - identity).reshape(n, -1)
        posed = shaped + (features @ pose_basis).reshape(n, n_vertices, 3)

    world_rotations, world_joints = _along_tree(xp, parents, rotations, joints)
    # A vertex at rest is expressed relative to its joint's rest position, so the
    # transform maps x to R x + (posed joint - R rest joint).
    offsets = world_joints - (world_rotations @ joints[..., None])[..., 0]

    blended_rotations = skinning_weights @ world_rotations.reshape(n, n_joints, 9)
    blended_rotations = blended_rotations.reshape(n, n_vertices, 3, 3)
    blended_offsets = skinning_weights @ offsets
    return blended_rotations, blended_offsets, posed


def _along_tree(xp: ModuleType, parents: tuple[int, ...], rotations: Any, joints: Any) -> tuple[Any, Any]:
    """World rotation (N x J x 3 x 3) and posed position (N x J x 3) of every joint."""
    world_rotations = [rotations[:, 0]]
    world_joints = [joints[:, 0]]
    for joint in range(1, len(parents)):
        parent = parents[joint]
        bone = (joints[:, joint] - joints[:, parent])[..., None]
        world_rotations.append(world_rotations[parent] @ rotations[:, joint])
        world_joints.append(world_joints[parent] + (world_rotations[parent] @ bone)[..., 0])
    return xp.stack(world_rotations, 1), xp.stack(world_joints, 1)
