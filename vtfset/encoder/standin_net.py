"""The stand-in encoder's network: a small CNN from a 224 x 224 crop to the contract's outputs.

Cheap on a CPU by design: a thin stem (16 channels, stride 2) takes the 224 crop to 112 x 112 at
once, yet it filters the full-resolution crop, so the mouth's and eyes' small movements are not
averaged away before the first filters; four more stride-2 stages of 3 x 3 conv reach 7 x 7. The
last map is flattened rather than averaged, because where a feature sits in the crop is what pose
and camera are made of. The trunk predicts every output dimension standardised (zero mean, unit
spread over the training set); `ExportedEncoder` adds the scale back so the ONNX model speaks the
contract's units.

`residual` turns the plain second conv of the 28 x 28 and 14 x 14 stages into a residual block (two
3 x 3 convs and a skip), tried for issue 17 (docs/models.md). Off, the network is built exactly as
the v1 encoder was.

The v2 encoder is a cascade (`CascadeEncoder`): StandinNet (stage 1) reads the crop as it comes and
gives pose and camera; `FaceAlign` resamples the crop so that the face always sits at the same place
and size; `RefineNet` (stage 2) reads that aligned face and gives identity, expression and pose again.
Why: stage 1 flattens its last map, so a mouth shape is a different input to its dense layers at
every place and size the crop's jitter puts the mouth; learning expression that way needs far more
renders than a CPU budget gives. Aligned, the mouth is always in the same cells, and the same
renders teach the expression many times over (docs/models.md measures it).
"""

from __future__ import annotations

import torch
from torch import nn

from vtfset.encoder.contract import OUTPUTS
from vtfset.heads.lbs import rotation_matrices

N_OUTPUTS = sum(OUTPUTS.values())  # 364: shape, tex, exp, pose, cam, light, detail in the contract's order


def _conv(inputs: int, outputs: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(inputs, outputs, 3, stride, 1, bias=False), nn.BatchNorm2d(outputs), nn.ReLU(inplace=True)]


class _Residual(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.body = nn.Sequential(*_conv(width, width, 1), nn.Conv2d(width, width, 3, 1, 1, bias=False),
                                  nn.BatchNorm2d(width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


def _trunk(widths: tuple[int, ...], residual: tuple[bool, bool] = (False, False)) -> nn.Sequential:
    """The convolutional trunk both stages use: a stride-2 stem and four stride-2 stages to 1/32 of
    the input's side, then a 1 x 1 conv to 32 channels for the flattening."""
    stem, w0, w1, w2, w3, w4 = widths

    def second(width: int, is_residual: bool) -> list[nn.Module]:
        return [_Residual(width)] if is_residual else _conv(width, width, 1)

    return nn.Sequential(
        *_conv(3, stem, 2),  # 1/2 of the side (224 -> 112 for stage 1)
        *_conv(stem, w0, 2),  # 1/4
        *_conv(w0, w1, 2), *second(w1, residual[0]),  # 1/8
        *_conv(w1, w2, 2), *second(w2, residual[1]),  # 1/16
        *_conv(w2, w3, 2), *_conv(w3, w3, 1),  # 1/32 (7 x 7 for stage 1)
        *_conv(w3, w4, 1),
        nn.Conv2d(w4, 32, 1),  # fewer channels before flattening keeps the first linear layer small
    )


class StandinNet(nn.Module):
    """224 x 224 RGB in [0, 1] -> N x 364 standardised outputs."""

    def __init__(self, widths: tuple[int, ...] = (16, 24, 32, 64, 96, 128), hidden: int = 512,
                 residual: tuple[bool, bool] = (False, False)) -> None:
        super().__init__()
        self.features = _trunk(widths, residual)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(32 * 7 * 7, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, N_OUTPUTS))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        # Centre the input: the network sees values around 0 whatever the image brightness scale.
        return self.head(self.features(image - 0.5))


class ExportedEncoder(nn.Module):
    """The trained net in the contract's units, one named output per parameter group."""

    def __init__(self, net: StandinNet, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("mean", mean.reshape(1, N_OUTPUTS).float())
        self.register_buffer("std", std.reshape(1, N_OUTPUTS).float())

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        values = self.net(image) * self.std + self.mean
        return tuple(torch.split(values, list(OUTPUTS.values()), dim=1))


class FaceAlign(nn.Module):
    """(crop N x 3 x 224 x 224, pose N x 6, cam N x 3) -> the face, N x 3 x size x size.

    The aligned square is centred on where the head's `anchor` point (metres, model space; the
    centroid of its neutral inner-face landmarks) lands under the global rotation about the `root`
    joint and DECA's camera, and its half-side is `half_extent` metres at the camera's scale. Crop
    coordinates are [-1, 1] edge to edge, as grid_sample's with align_corners=False. Roll is left
    in: it is small (+-10 degrees) and undoing it would tie the aligned image to the pose estimate.
    `jitter` (N x 3: centre x, centre y in crop units, log scale) moves the square during training
    as stage 1's errors move it on images it has not seen.
    """

    def __init__(self, anchor: torch.Tensor, root: torch.Tensor, half_extent: float, size: int) -> None:
        super().__init__()
        self.register_buffer("arm", (anchor - root).float().reshape(3, 1))
        self.register_buffer("root", root.float().reshape(1, 3))
        self.half_extent = float(half_extent)
        steps = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1  # pixel centres
        gy, gx = torch.meshgrid(steps, steps, indexing="ij")
        self.register_buffer("unit_grid", torch.stack([gx, gy], -1)[None])  # 1 x size x size x 2

    def forward(self, image: torch.Tensor, pose: torch.Tensor, cam: torch.Tensor,
                jitter: torch.Tensor | None = None) -> torch.Tensor:
        anchor = (rotation_matrices(torch, pose[:, :3]) @ self.arm)[..., 0] + self.root
        s = cam[:, 0]
        centre = torch.stack([s * (anchor[:, 0] + cam[:, 1]), -s * (anchor[:, 1] + cam[:, 2])], -1)
        half = s * self.half_extent
        if jitter is not None:
            centre, half = centre + jitter[:, :2], half * torch.exp(jitter[:, 2])
        grid = centre[:, None, None, :] + half[:, None, None, None] * self.unit_grid
        return nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class RefineNet(nn.Module):
    """Stage 2: the aligned face (size x size) and stage 1's standardised pose -> standardised outputs.

    StandinNet's trunk at the aligned size (size / 32 cells a side when flattened). Stage 1's pose
    joins the dense layers: how the face is turned tells the net how a mouth shape will look.
    """

    def __init__(self, size: int, outputs: int, widths: tuple[int, ...] = (16, 24, 32, 64, 96, 128),
                 hidden: int = 512, context: int = 6) -> None:
        super().__init__()
        self.features = _trunk(widths)
        cells = size // 32
        self.head = nn.Sequential(nn.Linear(32 * cells * cells + context, hidden), nn.ReLU(inplace=True),
                                  nn.Linear(hidden, outputs))

    def forward(self, face: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.features(face - 0.5).flatten(1), context], 1))


class CascadeEncoder(nn.Module):
    """Stage 1, alignment and stage 2 as one model in the contract's units (the v2 stand-in encoder).

    `groups` are the output groups stage 2 predicts (in the contract's order, `mean` and `std` their
    standardisation); the others (tex, cam, light, detail) stay stage 1's.
    """

    def __init__(self, stage1: ExportedEncoder, align: FaceAlign, refine: RefineNet, groups: tuple[str, ...],
                 mean: torch.Tensor, std: torch.Tensor, context_mean: torch.Tensor, context_std: torch.Tensor) -> None:
        super().__init__()
        self.stage1, self.align, self.refine, self.groups = stage1, align, refine, tuple(groups)
        self.register_buffer("mean", mean.reshape(1, -1).float())
        self.register_buffer("std", std.reshape(1, -1).float())
        self.register_buffer("context_mean", context_mean.reshape(1, -1).float())
        self.register_buffer("context_std", context_std.reshape(1, -1).float())

    def context(self, pose: torch.Tensor) -> torch.Tensor:
        return (pose - self.context_mean) / self.context_std

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        first = dict(zip(OUTPUTS, self.stage1(image)))
        face = self.align(image, first["pose"], first["cam"])
        refined = self.refine(face, self.context(first["pose"])) * self.std + self.mean
        parts = dict(zip(self.groups, torch.split(refined, [OUTPUTS[g] for g in self.groups], dim=1)))
        return tuple(parts.get(name, first[name]) for name in OUTPUTS)
