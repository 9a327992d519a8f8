"""The head's embedded landmarks as a function of (expression, pose), for one fixed shape, in torch.

A clip's fit evaluates the landmarks thousands of times. Linear blend skinning is linear in the
rest-pose vertices once the joints' transforms are known, so for landmark l (a weighted sum of
vertices u, weights c_lu, skinning weights w_uj):

    X_l = sum_j G_j P_jl + sum_j A_lj o_j,   P_jl = sum_u c_lu w_uj (v_u + pose correctives_u),
                                              A_lj = sum_u c_lu w_uj

with G_j, o_j joint j's world rotation and offset (lbs.blend_transforms' convention). In FLAME's
6-value pose the neck and eyes stay at rest, so every joint but the jaw turns with the root:
two rotations remain, the root's R and the jaw's R R_jaw, and P splits into a rigid part and the
jaw's, each linear in the expression (and, for FLAME's correctives, in the jaw's R_jaw - I). The
rig precomputes those bases once per clip (the clip's shape is fixed), so an evaluation costs
a product with 2 x L x 3 columns and no per-vertex work. The rest joints are regressed from the
whole mesh (linear in the expression: joints = J0 + e @ J_e). It gives the whole mesh's
landmarks to rounding (tests/test_fit.py).
"""

from __future__ import annotations

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from vtfset.heads import lbs
from vtfset.heads.layout import GLOBAL_ROTATION, JAW_ROTATION, N_SHAPE, ROTATION_ENTRIES, Joint
from vtfset.heads.model import HeadModel, LandmarkEmbedding


class LandmarkRig:
    def __init__(self, head: HeadModel, embedding: LandmarkEmbedding, shape: np.ndarray,
                 dtype: torch.dtype = torch.float64):
        # One BLAS thread: on some CPUs' kernels (OpenBLAS's SSE4.2 ones) a product split over two
        # threads rounds differently, and a Ray worker (1 thread) and a local one (2) must give the
        # same fit (docs/architecture.md, "Determinism"). The products are small.
        with threadpool_limits(1, user_api="blas"):
            self._build(head, embedding, shape, dtype)

    def _build(self, head: HeadModel, embedding: LandmarkEmbedding, shape: np.ndarray, dtype: torch.dtype) -> None:
        if head.parents[Joint.JAW] != Joint.NECK or head.parents[Joint.NECK] != Joint.ROOT:
            raise ValueError(f"{head.name}: the rig expects FLAME's tree (jaw under neck under root), "
                             f"got parents {head.parents}")
        # Neck and eyes at rest put every joint but the jaw on the root's rigid motion.
        used, inverse = np.unique(embedding.vertex_index, return_inverse=True)
        shape = np.asarray(shape, np.float64).reshape(N_SHAPE)
        shaped = head.template + head.shape_basis @ shape  # V x 3: the clip's identity at rest
        regressor = np.asarray(head.joint_regressor, np.float64)
        exp_basis = np.asarray(head.expression_basis, np.float64)  # V x 3 x E
        n_exp = exp_basis.shape[2]

        # combine[l, u]: the embedding's weight of used vertex u in landmark l.
        combine = np.zeros((len(embedding), len(used)))
        np.add.at(combine, (np.repeat(np.arange(len(embedding)), embedding.vertex_index.shape[1]), inverse.ravel()),
                  np.asarray(embedding.weights, np.float64).ravel())
        weights = np.asarray(head.skinning_weights, np.float64)[used]  # U x J
        jaw = weights[:, Joint.JAW]
        rigid = weights.sum(1) - jaw
        # Per group (rigid, jaw): rest part L x 3 and expression part E x (L*3).
        rest, per_exp = [], []
        for w in (rigid, jaw):
            m = combine * w  # L x U
            rest.append(m @ shaped[used])
            per_exp.append(np.einsum("lu,uce->elc", m, exp_basis[used]).reshape(n_exp, -1))

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

        self.n_landmarks = len(embedding)
        self.rest = t(np.stack(rest))  # 2 x L x 3
        self.exp_basis = t(np.concatenate(per_exp, 1))  # E x (2 * L * 3)
        self.joint_weights = t(combine @ weights)  # L x J: A
        self.joints_rest = t(regressor @ shaped)  # J x 3
        self.joints_exp = t(np.einsum("jv,vce->ejc", regressor, exp_basis).reshape(n_exp, -1))  # E x 3J
        self.correctives = None  # FLAME's pose correctives, driven by the jaw's R - I (the rest are at rest)
        if head.pose_correctives is not None:
            features = slice((Joint.JAW - 1) * ROTATION_ENTRIES, Joint.JAW * ROTATION_ENTRIES)
            pose_basis = np.asarray(head.pose_correctives, np.float64)[used][:, :, features]  # U x 3 x 9
            self.correctives = t(np.concatenate(
                [np.einsum("lu,ucf->flc", combine * w, pose_basis).reshape(ROTATION_ENTRIES, -1) for w in (rigid, jaw)],
                1))  # 9 x (2 * L * 3)

    def landmarks(self, exp: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """N x L x 3 model-space landmarks for exp N x 50, pose N x 6."""
        n, n_landmarks = exp.shape[0], self.n_landmarks
        root, jaw = lbs.rotation_matrices(torch, torch.stack([pose[:, GLOBAL_ROTATION], pose[:, JAW_ROTATION]], 1)).unbind(1)
        jaw_world = _matmul(root, jaw)
        joints = self.joints_rest + (exp @ self.joints_exp).reshape(n, -1, 3)  # N x J x 3, at rest
        # Every joint but the jaw turns with the root about the root joint; the jaw about its own
        # joint, which the root's turn carries. Offsets o_j = world position - G_j @ rest position.
        origin = joints[:, Joint.ROOT]
        jaw_at = origin + _apply(root, joints[:, Joint.JAW] - origin)
        offsets = (origin - _apply(root, origin))[:, None].repeat(1, joints.shape[1], 1)
        offsets[:, Joint.JAW] = jaw_at - _apply(jaw_world, joints[:, Joint.JAW])

        parts = exp @ self.exp_basis
        if self.correctives is not None:
            identity = torch.eye(3, dtype=exp.dtype)
            parts = parts + (jaw - identity).reshape(n, -1) @ self.correctives
        parts = self.rest + parts.reshape(n, 2, n_landmarks, 3)  # rigid, jaw
        turn = torch.stack([root, jaw_world], 1)  # N x 2 x 3 x 3
        turned = (parts @ turn.transpose(-1, -2)).sum(1)  # R @ p for every landmark of both parts
        return turned + self.joint_weights @ offsets


def _apply(r: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """r @ p for N x 3 x 3 rotations and N x 3 points, as sums of products: torch's batched product
    of single 3 x 3 matrices loops over the batch and is far slower on a CPU."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return torch.stack([r[..., i, 0] * x + r[..., i, 1] * y + r[..., i, 2] * z for i in range(3)], -1)


def _matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b for N x 3 x 3 matrices (see _apply)."""
    return torch.stack([_apply(a, b[..., :, j]) for j in range(3)], -1)
