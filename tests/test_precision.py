"""encode.precision = "fp16": the pack's fp32 encoder converted at load keeps the contract and its
figures (run here on the CPU, which is slower at fp16; on a GPU it is what tensor cores take)."""

import numpy as np

from vtfset.encoder.contract import OUTPUTS, Encoder, half_precision
from vtfset.packs import load_pack
from vtfset.encoder.standin_data import StandinTrainConfig, render_set


def test_the_half_precision_encoder_keeps_the_contract_and_its_outputs():
    model = load_pack("standin").path("encoder")
    full, half = Encoder.load(model), Encoder.load(model, half=True)
    assert half.report.ok and half.report.layout == full.report.layout
    # Faces, not noise: the v2 encoder is a cascade whose second stage looks where the first says the
    # face is, and on noise that place is arbitrary (often off the crop), so rounding moves it further.
    rendered, _ = render_set(3, 4, StandinTrainConfig())
    images = np.ascontiguousarray(rendered.transpose(0, 3, 1, 2), dtype=np.float32) / 255
    a, b = full(images), half(images)
    for name in OUTPUTS:
        assert b[name].dtype == np.float32 and b[name].shape == a[name].shape
        scale = np.abs(a[name]).max() + 1e-6
        assert np.abs(b[name] - a[name]).max() < 0.02 * scale, name  # float16 rounding, no more


def test_the_converted_model_holds_its_weights_in_float16():
    import onnx

    model = onnx.load_from_string(half_precision(load_pack("standin").path("encoder")))
    kinds = {t.data_type for t in model.graph.initializer if t.dims and np.prod(t.dims) > 64}
    assert onnx.TensorProto.FLOAT16 in kinds
    assert {i.type.tensor_type.elem_type for i in model.graph.input} == {onnx.TensorProto.FLOAT}
