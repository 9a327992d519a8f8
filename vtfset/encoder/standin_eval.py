"""How well a stand-in-style encoder recovers the stand-in's parameters from fresh renders: errors
and correlations against the truth, beside the constant-mean guess every figure must beat.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vtfset.encoder.contract import INPUT_SIZE, OUTPUTS, Encoder
from vtfset.packs import load_pack
from vtfset.heads.layout import GLOBAL_ROTATION, JAW_ROTATION
from vtfset.heads.standin import STANDIN_ASSET, Part, load_standin
from vtfset.pose import geodesic_degrees

from .standin_data import N_NAMED_EXPRESSIONS, StandinTrainConfig, group_slices, render_set





def accuracy(predicted: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Errors of predicted against true parameters (dicts of N x width arrays, the contract's groups)."""
    rotation = geodesic_degrees(predicted["pose"][:, GLOBAL_ROTATION], truth["pose"][:, GLOBAL_ROTATION])
    jaw = geodesic_degrees(predicted["pose"][:, JAW_ROTATION], truth["pose"][:, JAW_ROTATION])
    scale = np.abs(predicted["cam"][:, 0] / truth["cam"][:, 0] - 1)
    # Translation error in pixels of the 224 crop: a model-space shift d moves the image by s d x 112.
    shift = np.linalg.norm(predicted["cam"][:, 1:] - truth["cam"][:, 1:], axis=1)
    shift_px = shift * truth["cam"][:, 0] * INPUT_SIZE / 2
    return {
        "n": int(len(rotation)),
        "rotation_median_deg": float(np.median(rotation)), "rotation_p90_deg": float(np.percentile(rotation, 90)),
        "jaw_median_deg": float(np.median(jaw)), "jaw_p90_deg": float(np.percentile(jaw, 90)),
        "exp_mae": float(np.mean(np.abs(predicted["exp"] - truth["exp"]))),
        "exp_mae_named": float(np.mean(np.abs(predicted["exp"][:, :N_NAMED_EXPRESSIONS] -
                                              truth["exp"][:, :N_NAMED_EXPRESSIONS]))),
        "shape_mae": float(np.mean(np.abs(predicted["shape"] - truth["shape"]))),
        "cam_scale_rel_median": float(np.median(scale)), "cam_scale_rel_p90": float(np.percentile(scale, 90)),
        "cam_shift_px_median": float(np.median(shift_px)), "cam_shift_px_p90": float(np.percentile(shift_px, 90)),
        "detail_mae": float(np.mean(np.abs(predicted["detail"] - truth["detail"]))),
    }


def expression_vertex_error_mm(exp: np.ndarray, truth: dict[str, np.ndarray], head_asset: str | Path = STANDIN_ASSET
                               ) -> float:
    """Mean per-vertex distance (mm) over the skin between the head with expression exp and with the
    true one, everything else true and the head unrotated: the expression's error alone."""
    standin = load_standin(head_asset)
    skin = standin.vertex_part == Part.SKIN
    pose = truth["pose"].copy()
    pose[:, :3] = 0
    true_vertices = standin.head.vertices(truth["shape"], truth["exp"], pose)[:, skin]
    vertices = standin.head.vertices(truth["shape"], exp, pose)[:, skin]
    return float(np.linalg.norm(vertices - true_vertices, axis=2).mean() * 1000)


def evaluate_encoder(pack_or_onnx_path: str | Path = "standin", n: int = 500, seed: int = 1000,
                     config: StandinTrainConfig = StandinTrainConfig(), workers: int = 1) -> dict:
    """Accuracy of an encoder (a pack reference or an .onnx file) on n fresh renders from seed.

    Use a seed the encoder was not trained on (training uses config.seed and config.seed + 1).
    """
    path = Path(pack_or_onnx_path)
    onnx_path = path if path.suffix == ".onnx" else load_pack(pack_or_onnx_path).path("encoder")
    images, labels = render_set(n, seed, config, workers)
    encoder = Encoder.load(onnx_path, threads=config.threads)
    parts = [encoder(np.ascontiguousarray(images[s:s + 64].transpose(0, 3, 1, 2), dtype=np.float32) / 255)
             for s in range(0, n, 64)]
    predicted = {name: np.concatenate([p[name] for p in parts]) for name in OUTPUTS}
    truth = {name: labels[:, part] for name, part in group_slices().items()}
    figures = accuracy(predicted, truth)
    figures["exp_vertex_mm"] = expression_vertex_error_mm(predicted["exp"], truth, config.head_asset)
    # The same for a constant guess of no expression: what the encoder's figure is to be read against.
    figures["exp_vertex_mm_if_zero"] = expression_vertex_error_mm(np.zeros_like(truth["exp"]), truth,
                                                                  config.head_asset)
    figures.update(constant_mean_figures(truth))
    figures.update(correlations(predicted, truth))
    figures.update(encoder=str(onnx_path), seed=seed)
    return figures


def constant_mean_figures(truth: dict[str, np.ndarray]) -> dict[str, float]:
    """The mean absolute errors of guessing the truth's mean for every render: the level an encoder
    that saw nothing would reach (read each encoder figure against it)."""
    def mae(values: np.ndarray) -> float:
        return float(np.mean(np.abs(values - values.mean(0))))

    return {"exp_mae_constant": mae(truth["exp"]), "exp_mae_named_constant": mae(truth["exp"][:, :N_NAMED_EXPRESSIONS]),
            "shape_mae_constant": mae(truth["shape"]), "detail_mae_constant": mae(truth["detail"])}


def correlations(predicted: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean over a group's dimensions of the correlation of output and truth (1: recovered, 0: not seen)."""
    def mean_correlation(name: str, columns: slice = slice(None)) -> float:
        p, t = predicted[name][:, columns], truth[name][:, columns]
        p, t = p - p.mean(0), t - t.mean(0)
        r = (p * t).sum(0) / np.sqrt((p * p).sum(0) * (t * t).sum(0)).clip(1e-12)
        return float(np.mean(r))

    return {"exp_corr": mean_correlation("exp"), "exp_named_corr": mean_correlation("exp", slice(N_NAMED_EXPRESSIONS)),
            "exp_other_corr": mean_correlation("exp", slice(N_NAMED_EXPRESSIONS, None)),
            "shape_corr": mean_correlation("shape"), "shape_first10_corr": mean_correlation("shape", slice(10)),
            "detail_corr": mean_correlation("detail")}

