"""The head's embedded landmarks as a function of (expression, pose), for one fixed shape, in torch.

A clip's fit evaluates the landmarks thousands of times, and only the few hundred vertices the
embedding weighs matter. The rig shapes the mesh once (the clip's identity), regresses the rest
joints from the whole mesh as `HeadModel.vertices` does (joints are linear in the blend
coefficients, so joints = J0 + exp @ J_exp exactly), and then skins just those vertices with the
same code (`lbs.blend_transforms`). The landmarks it gives equal the whole mesh's to rounding.
"""

from __future__ import annotations

import numpy as np
import torch

from vtfset.heads import lbs
from vtfset.heads.layout import N_SHAPE
from vtfset.heads.model import HeadModel, LandmarkEmbedding, _joint_rotvecs


class LandmarkRig:
    def __init__(self, head: HeadModel, embedding: LandmarkEmbedding, shape: np.ndarray,
                 dtype: torch.dtype = torch.float64):
        used, inverse = np.unique(embedding.vertex_index, return_inverse=True)
        shape = np.asarray(shape, np.float64).reshape(N_SHAPE)
        shaped = head.template + head.shape_basis @ shape  # V x 3: the clip's identity at rest
        regressor = np.asarray(head.joint_regressor, np.float64)
        exp_basis = np.asarray(head.expression_basis, np.float64)  # V x 3 x E

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

        self.parents = head.parents
        self.rest = t(shaped[used])  # U x 3
        self.exp_basis = t(exp_basis[used].reshape(len(used) * 3, -1).T)  # E x 3U
        self.joints_rest = t(regressor @ shaped)  # J x 3
        self.joints_exp = t(np.einsum("jv,vce->ejc", regressor, exp_basis).reshape(exp_basis.shape[2], -1))  # E x 3J
        self.skinning = t(head.skinning_weights[used])  # U x J
        self.pose_basis = None
        if head.pose_correctives is not None:
            self.pose_basis = t(np.asarray(head.pose_correctives, np.float64)[used].reshape(len(used) * 3, -1).T)
        # The embedding as a dense L x U matrix: a matrix product is far cheaper to differentiate
        # than a gather of L x K vertices.
        combine = np.zeros((len(embedding), len(used)))
        np.add.at(combine, (np.repeat(np.arange(len(embedding)), embedding.vertex_index.shape[1]), inverse.ravel()),
                  np.asarray(embedding.weights, np.float64).ravel())
        self.combine = t(combine)

    def landmarks(self, exp: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """N x L x 3 model-space landmarks for exp N x 50, pose N x 6."""
        n = exp.shape[0]
        shaped = self.rest + (exp @ self.exp_basis).reshape(n, -1, 3)
        joints = self.joints_rest + (exp @ self.joints_exp).reshape(n, -1, 3)
        rotations, offsets, rest = lbs.blend_transforms(torch, shaped, joints, _joint_rotvecs(torch, pose),
                                                        self.parents, self.skinning, self.pose_basis)
        # rotation @ vertex as a sum of products: a batched product of 3 x 3 matrices is far slower.
        posed = (rotations * rest[..., None, :]).sum(-1) + offsets  # N x U x 3
        u = posed.shape[1]
        return (self.combine @ posed.transpose(0, 1).reshape(u, -1)).reshape(-1, n, 3).transpose(0, 1)
