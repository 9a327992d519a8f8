"""The bundled stand-in encoder: the pack, the contract, its accuracy on fresh renders, and the
reproducibility of its training recipe (on a tiny run; the full run takes half an hour)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vtfset.encoder.contract import OUTPUTS, Encoder
from vtfset.packs import load_pack
from vtfset.encoder.standin_data import StandinTrainConfig, render_set
from vtfset.encoder.standin_eval import constant_mean_figures, correlations, evaluate_encoder
from vtfset.encoder.standin_train import train_net, train_refiner
from vtfset.pose import geodesic_degrees

MAX_ENCODER_BYTES = 10_000_000  # issue 17: the fp32 ONNX small enough to ship
MAX_PACK_BYTES = 20_000_000  # with the int8 variant, the head and the detail decoder beside it
# Issue 5's targets are medians of at most 3 (global rotation) and 2 (jaw) degrees; on 500 renders
# the shipped encoder has 2.70 and 1.54 (docs/models.md). The median of only 30 renders scatters:
# over five seeds it was 2.5-3.5 degrees for rotation and 1.3-1.7 for the jaw. So the jaw keeps the
# target and rotation gets a looser bound here; the full figure is measured with evaluate_encoder.
ROTATION_MEDIAN_DEG = 4.0
JAW_MEDIAN_DEG = 2.0
NAMED_EXPRESSION_CORRELATION = 0.4
EXPRESSION_MAE_OVER_CONSTANT = 0.95


def test_pack_loads_and_encoder_meets_the_contract():
    pack = load_pack("standin")  # verifies every sha256
    assert pack.kind == "standin"
    assert pack.path("encoder").stat().st_size <= MAX_ENCODER_BYTES
    assert sum(path.stat().st_size for path, _ in pack.files.values()) <= MAX_PACK_BYTES
    encoder = Encoder.load(pack.path("encoder"))
    assert encoder.report.ok and encoder.report.layout == "named" and encoder.report.dynamic_batch
    for n in (1, 3):
        out = encoder(np.full((n, 3, 224, 224), 0.5, np.float32))
        assert {name: value.shape for name, value in out.items()} == {name: (n, w) for name, w in OUTPUTS.items()}


@pytest.mark.slow  # renders many frames
def test_accuracy_on_fresh_renders_meets_the_targets():
    figures = evaluate_encoder("standin", n=30, seed=777)
    assert figures["rotation_median_deg"] <= ROTATION_MEDIAN_DEG, figures
    assert figures["jaw_median_deg"] <= JAW_MEDIAN_DEG, figures
    # Pack 2 sees expression (issue 17): on 500 renders the named movements correlate 0.58 with the
    # truth and the MAE is 0.87x the constant mean's; on 30 renders of three seeds 0.54-0.57 and
    # 0.88-0.90x. Pack 1 had 0.19 and 0.98x, and fails both.
    assert figures["exp_named_corr"] >= NAMED_EXPRESSION_CORRELATION, figures
    assert figures["exp_mae"] <= EXPRESSION_MAE_OVER_CONSTANT * figures["exp_mae_constant"], figures


def test_rotation_error_is_the_geodesic_angle():
    a = np.array([[0.0, 0.2, 0.0]])
    b = np.array([[0.0, 0.2 + np.radians(5), 0.0]])
    assert geodesic_degrees(a, b)[0] == pytest.approx(5.0)


@pytest.mark.slow  # renders many frames
def test_renders_depend_only_on_seed_and_index():
    config = replace(StandinTrainConfig(), chunk=3)
    images, labels = render_set(4, 5, config)
    again_images, again_labels = render_set(2, 5, replace(config, chunk=2))  # other chunking, same samples
    assert np.array_equal(images[:2], again_images) and np.array_equal(labels[:2], again_labels)


@pytest.mark.slow  # a training run
def test_tiny_training_run_is_bit_identical_from_its_seed():
    config = replace(StandinTrainConfig(), samples=64, epochs=1, batch=32)
    images, labels = render_set(config.samples, config.seed, config)
    runs = [train_net(images, labels, config, log=lambda line: None)[0].state_dict() for _ in range(2)]
    assert runs[0].keys() == runs[1].keys()
    for name in runs[0]:
        assert np.array_equal(runs[0][name].numpy(), runs[1][name].numpy()), name


@pytest.mark.slow  # a training run
def test_tiny_cascade_training_is_bit_identical_from_its_seed():
    """Stage 2 trains on faces aligned by stage 1, with seeded jitter: the same seed, the same weights."""
    config = replace(StandinTrainConfig(), samples=64, epochs=1, refine_epochs=1, batch=32)
    images, labels = render_set(config.samples, config.seed, config)
    stage1 = train_net(images, labels, config, log=lambda line: None)[0]
    runs = [train_refiner(images, labels, stage1, config, log=lambda line: None)[0].state_dict() for _ in range(2)]
    assert runs[0].keys() == runs[1].keys() and any(name.startswith("refine.") for name in runs[0])
    for name in runs[0]:
        assert np.array_equal(runs[0][name].numpy(), runs[1][name].numpy()), name


def test_the_reference_figures_score_a_perfect_and_a_blind_encoder():
    rng = np.random.default_rng(3)
    truth = {name: rng.normal(0, 1, (400, width)) for name, width in OUTPUTS.items()}
    perfect = correlations(truth, truth)
    assert all(value == pytest.approx(1.0) for value in perfect.values()), perfect
    # An encoder that ignores the image and answers noise: no correlation, and the constant guess's
    # error is that of a standard normal about its mean (sqrt(2 / pi)).
    blind = correlations({name: rng.normal(0, 1, value.shape) for name, value in truth.items()}, truth)
    assert all(abs(value) < 0.05 for value in blind.values()), blind
    constant = constant_mean_figures(truth)
    assert constant["exp_mae_constant"] == pytest.approx(np.sqrt(2 / np.pi), rel=0.03)


def test_face_align_puts_the_head_anchor_at_the_centre_at_a_fixed_size():
    """Stage 2's input: wherever the crop's jitter put the face, the anchor lands mid-square, and
    the square's side follows the camera's scale."""
    import torch

    from vtfset.encoder.standin_train import face_align

    size = 256  # so that the crop is enlarged and bilinear sampling keeps the dot's mass
    config = replace(StandinTrainConfig(), refine_size=size)
    align = face_align(config)
    pose = torch.tensor([[0.1, -0.3, 0.05, 0.2, 0.0, 0.0]])
    for cam in ([8.0, 0.01, 0.02], [10.0, -0.02, 0.0]):
        cam = torch.tensor([cam])
        # Where the anchor lands in the 224 crop, rotated here by the matrix exponential (not by the
        # Rodrigues formula FaceAlign uses) about the root joint and projected with DECA's camera.
        anchor = (torch.linalg.matrix_exp(_skew(pose[0, :3])) @ align.arm)[:, 0] + align.root[0]
        x = cam[0, 0] * (anchor[0] + cam[0, 1])
        y = -cam[0, 0] * (anchor[1] + cam[0, 2])
        image = torch.zeros(1, 3, 224, 224)
        column, row = int((x + 1) * 112), int((y + 1) * 112)
        image[0, :, row - 1:row + 2, column - 1:column + 2] = 1.0
        face = align(image, pose, cam)[0, 0]
        peak = np.unravel_index(int(face.argmax()), face.shape)
        centre = (size - 1) / 2
        assert abs(peak[0] - centre) <= 4 and abs(peak[1] - centre) <= 4, (cam, peak)
        # The square's half-side is s x half_extent crop units, i.e. 112 s half_extent crop pixels
        # over size / 2 aligned pixels: the 3 x 3 dot covers 9 x (that ratio)^2 aligned pixels.
        magnification = (size / 2) / (112 * float(cam[0, 0]) * align.half_extent)
        assert float(face.sum()) == pytest.approx(9 * magnification ** 2, rel=0.1), cam


def _skew(r):
    import torch

    zero = torch.zeros(())
    return torch.stack([torch.stack([zero, -r[2], r[1]]), torch.stack([r[2], zero, -r[0]]),
                        torch.stack([-r[1], r[0], zero])])


@pytest.mark.slow  # a training run
def test_the_cascade_exports_to_onnx_and_matches_torch(tmp_path):
    """The v2 encoder's graph (stage 1, the resampling, stage 2) runs in onnxruntime as in torch."""
    import torch

    from vtfset.encoder.standin_net import CascadeEncoder, ExportedEncoder, RefineNet, StandinNet
    from vtfset.encoder.standin_data import group_slices
    from vtfset.encoder.standin_train import export_onnx, face_align

    torch.manual_seed(0)
    n = sum(OUTPUTS.values())
    stage1 = ExportedEncoder(StandinNet(), torch.zeros(n), torch.ones(n) * 0.01).eval()
    config = StandinTrainConfig()
    refine = RefineNet(config.refine_size, 156)
    cascade = CascadeEncoder(stage1, face_align(config), refine, ("shape", "exp", "pose"), torch.zeros(156),
                             torch.ones(156), torch.zeros(6), torch.ones(6)).eval()
    with torch.no_grad():  # a camera that frames the head, so the aligned square lies inside the crop
        stage1.mean[0, group_slices()["cam"]] = torch.tensor([9.0, 0.0, 0.02])
    path = export_onnx(cascade, tmp_path / "cascade.onnx")
    images = np.random.default_rng(1).random((3, 3, 224, 224), dtype=np.float32)
    out = Encoder.load(path)(images)
    with torch.no_grad():
        expected = dict(zip(OUTPUTS, cascade(torch.from_numpy(images))))
    for name in OUTPUTS:
        assert np.allclose(out[name], expected[name].numpy(), atol=1e-4), name
