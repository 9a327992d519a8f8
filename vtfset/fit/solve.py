"""One clip's fit: the head's motion that best explains Face Mesh's points, frame by frame, jointly.

Unknowns per frame t: global rotation r_t and jaw j_t (axis-angle), expression e_t (50) and DECA's
camera c_t = (s, tx, ty); the shape beta is the clip's identity (the encoder's median) and held.
The energy, over the whole clip at once:

    E = 1/|T| sum_t in T  sum_l w_l rho(|P(c_t, X_l(beta, e_t, r_t, j_t)) - y_tl|)  / sum_l w_l    (data)
      + lambda_e mean_t |e_t|^2 + lambda_j mean_t |D j_t|^2 + lambda_r mean_t |r_t - r0_t|^2      (priors)
      + mean_t ( mu_p |a(r, j)_t|^2 + mu_e |a(e)_t|^2 + mu_c |a(log s, 100 t)_t|^2 )              (temporal)

with y_tl Face Mesh's point l on frame t (512-crop pixels), X_l the embedded landmark, P DECA's
orthographic camera taken into the 512 crop through the encoder's 224 <- 512 transform, rho the
Cauchy loss sigma^2 log(1 + d^2 / sigma^2) (a few bad points do not drag the head), w_l the
region weights (lips high, the sliding outline low), r0_t the encoder's global rotation (the
anchor: Face Mesh's points are a weaker witness of the head's rotation than of the mouth), T the
frames the mesh measured (the others
are held by the temporal term alone), D = diag(1, 10, 10) (a jaw opens about its x axis), and a(.)
the second difference over frames. Minimised by L-BFGS with a fixed iteration count in float64,
starting at the encoder's values: first the rigid part (rotation, camera) and then everything frame
by frame (no temporal term), then everything jointly. A
result worse than the start, non-finite, or one that left any face (see MAX_*) is a divergence:
the encoder's values are kept and the clip flagged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vtfset.heads.layout import GLOBAL_ROTATION, JAW_ROTATION
from vtfset.heads.model import HeadModel, LandmarkEmbedding
from vtfset.pose import geodesic_degrees

from .config import FitConfig
from .regions import point_weights
from .rig import LandmarkRig

ENCODER_SIZE = 224  # DECA's input: the crop the camera is expressed in
JAW_AXES = (1.0, 10.0, 10.0)  # the jaw prior's weight per axis, x (opening) first
RIGID_SHARE = 3  # the rigid phase gets iterations // RIGID_SHARE of them
JOINT_SHARE = 1  # and the final, temporally coupled phase iterations // JOINT_SHARE
# Beyond these the fit has left any face: a divergence. |e| far outside the face model's range; a
# camera scale halved or doubled, or a head turned 45 degrees away from the encoder's.
MAX_EXPRESSION = 12.0
MAX_SCALE_CHANGE = np.log(2.0)
MAX_ROTATION_CHANGE_DEG = 45.0


@dataclass(frozen=True)
class FitOutcome:
    coefficients: dict[str, np.ndarray]  # the contract's arrays, fitted (tex, light, detail the encoder's)
    residual_px: np.ndarray  # N: weighted mean point distance; NaN on frames the mesh did not measure
    figures: dict


def _pixels_from_encoder(crop224_from_crop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (2 x 2), b (2): continuous 512-crop pixels = A @ continuous 224 pixels + b."""
    shift = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])  # OpenCV pixel centres to continuous
    m = shift @ np.linalg.inv(np.asarray(crop224_from_crop, np.float64)) @ np.linalg.inv(shift)
    return m[:2, :2], m[:2, 2]


def _second_difference(x: torch.Tensor) -> torch.Tensor:
    return x[2:] - 2 * x[1:-1] + x[:-2] if len(x) > 2 else x[:0]


def fit_clip(head: HeadModel, embedding: LandmarkEmbedding, raw: dict[str, np.ndarray], points: np.ndarray,
             measured: np.ndarray, crop224_from_crop: np.ndarray, config: FitConfig) -> FitOutcome:
    """Fit one clip (see the module's energy). points: N x 468 x 2+ Face Mesh points in OpenCV pixel
    coordinates of the crop; measured: N bools; raw: the encoder's arrays."""
    # One thread: the runner fits clips in parallel, and a product summed by several threads can
    # round differently, so the same clip always gives the same bytes.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _fit(head, embedding, raw, points, measured, crop224_from_crop, config)
    finally:
        torch.set_num_threads(threads)


def _fit(head: HeadModel, embedding: LandmarkEmbedding, raw: dict[str, np.ndarray], points: np.ndarray,
         measured: np.ndarray, crop224_from_crop: np.ndarray, config: FitConfig) -> FitOutcome:
    n = len(raw["pose"])
    ids = embedding.point_ids if embedding.point_ids is not None else np.arange(len(embedding))
    dtype = torch.float64
    shape = np.median(raw["shape"].astype(np.float64), axis=0)
    rig = LandmarkRig(head, embedding, shape, dtype)
    a, b = (torch.as_tensor(v, dtype=dtype) for v in _pixels_from_encoder(crop224_from_crop))
    observed = torch.as_tensor(np.asarray(points, np.float64)[:, ids, :2] + 0.5, dtype=dtype)
    weights = torch.as_tensor(point_weights(ids, config), dtype=dtype)
    frames = torch.as_tensor(np.asarray(measured, bool))
    n_measured = max(int(frames.sum()), 1)
    sigma2 = config.robust_px ** 2
    jaw_axes = torch.as_tensor(JAW_AXES, dtype=dtype)

    pose0 = torch.as_tensor(raw["pose"], dtype=dtype)
    exp0 = torch.as_tensor(raw["exp"], dtype=dtype)
    cam0 = torch.as_tensor(raw["cam"], dtype=dtype)
    log_s0 = torch.log(cam0[:, :1].clamp_min(1e-6))
    # Unknowns as offsets from the encoder, scaled to similar magnitudes (0.1 rad, 0.1 in log scale,
    # 0.01 model units of translation), which L-BFGS's first steps need.
    d_rot = torch.zeros(n, 3, dtype=dtype, requires_grad=True)
    d_jaw = torch.zeros(n, 3, dtype=dtype, requires_grad=True)
    d_exp = torch.zeros(n, exp0.shape[1], dtype=dtype, requires_grad=True)
    d_scale = torch.zeros(n, 1, dtype=dtype, requires_grad=True)
    d_shift = torch.zeros(n, 2, dtype=dtype, requires_grad=True)

    def current():
        rot, jaw = pose0[:, :3] + 0.1 * d_rot, pose0[:, 3:] + 0.1 * d_jaw
        log_s = log_s0 + 0.1 * d_scale
        shift = cam0[:, 1:] + 0.01 * d_shift
        return rot, jaw, exp0 + d_exp, log_s, shift

    def energy(parts: bool = False, coupled: bool = True):
        rot, jaw, exp, log_s, shift = current()
        model = rig.landmarks(exp, torch.cat([rot, jaw], 1))
        xy = torch.exp(log_s)[:, None] * (model[..., :2] + shift[:, None])
        pixels224 = (torch.stack([xy[..., 0], -xy[..., 1]], -1) + 1) * (ENCODER_SIZE / 2)
        predicted = pixels224 @ a.T + b
        d2 = ((predicted - observed) ** 2).sum(-1)
        rho = sigma2 * torch.log1p(d2 / sigma2)
        per_frame = (rho * weights).sum(1) / weights.sum()
        data = (per_frame * frames).sum() / n_measured
        prior = (config.prior_exp * (exp ** 2).sum(1).mean() + config.prior_jaw * ((jaw ** 2) * jaw_axes).sum(1).mean()
                 + config.anchor_rotation * ((0.1 * d_rot) ** 2).sum(1).mean())
        temporal = 0.0 if not coupled else (config.temporal_pose * (_second_difference(torch.cat([rot, jaw], 1)) ** 2).sum()
                    + config.temporal_exp * (_second_difference(exp) ** 2).sum()
                    + config.temporal_cam * (_second_difference(torch.cat([log_s, 100 * shift], 1)) ** 2).sum()) / n
        total = data + prior + temporal
        if parts:
            distance = (torch.sqrt(d2) * weights).sum(1) / weights.sum()
            return total, {"data": float(data), "prior": float(prior), "temporal": float(temporal)}, distance
        return total

    def minimise(variables, iterations: int, coupled: bool) -> dict:
        optimiser = torch.optim.LBFGS(variables, lr=1.0, max_iter=iterations, history_size=20,
                                      tolerance_grad=1e-10, tolerance_change=1e-14, line_search_fn="strong_wolfe")

        def closure():
            optimiser.zero_grad()
            value = energy(coupled=coupled)
            value.backward()
            return value

        optimiser.step(closure)
        state = optimiser.state[optimiser.param_groups[0]["params"][0]]
        return {"iterations": int(state.get("n_iter", 0)), "evaluations": int(state.get("func_evals", 0))}

    with torch.no_grad():
        start, start_parts, start_distance = energy(parts=True)
    # Frames apart first (each frame's problem is small and well conditioned), then the clip jointly:
    # the temporal term couples every frame to its neighbours, which L-BFGS converges on slowly
    # from far away but quickly from the frames' own optima.
    everything = [d_rot, d_jaw, d_exp, d_scale, d_shift]
    phases = {"rigid": minimise([d_rot, d_scale, d_shift], max(1, config.iterations // RIGID_SHARE), coupled=False),
              "per_frame": minimise(everything, config.iterations, coupled=False)}
    _bridge(everything, np.asarray(measured, bool))
    phases["joint"] = minimise(everything, max(1, config.iterations // JOINT_SHARE), coupled=True)
    with torch.no_grad():
        end, end_parts, distance = energy(parts=True)
        rot, jaw, exp, log_s, shift = current()

    fitted_exp = exp.numpy()
    turned = geodesic_degrees(raw["pose"][:, GLOBAL_ROTATION], rot.numpy()) if n else np.zeros(0)
    diverged = (not np.isfinite(float(end)) or float(end) > float(start)
                or not np.all(np.isfinite(fitted_exp)) or float(np.abs(fitted_exp).max(initial=0)) > MAX_EXPRESSION
                or float((log_s - log_s0).abs().max()) > MAX_SCALE_CHANGE
                or float(np.max(turned, initial=0)) > MAX_ROTATION_CHANGE_DEG)
    coefficients = {k: np.asarray(v, np.float32) for k, v in raw.items()}
    coefficients["shape"] = np.repeat(shape[None].astype(np.float32), n, 0)
    if not diverged:
        coefficients["pose"] = torch.cat([rot, jaw], 1).numpy().astype(np.float32)
        coefficients["exp"] = fitted_exp.astype(np.float32)
        coefficients["cam"] = torch.cat([torch.exp(log_s), shift], 1).numpy().astype(np.float32)
    kept = (distance if not diverged else start_distance).numpy().copy()
    kept[~np.asarray(measured, bool)] = np.nan
    good = kept[np.isfinite(kept)]
    figures = {
        "frames": n, "measured_frames": int(np.asarray(measured, bool).sum()), "points": len(ids),
        "diverged": bool(diverged), "phases": phases,
        "energy": {"start": round(float(start), 4), "end": round(float(end), 4) if np.isfinite(float(end)) else None,
                   "start_parts": _rounded(start_parts), "end_parts": _rounded(end_parts)},
        "residual_px": {"median": _stat(np.median, good), "p95": _stat(lambda x: np.percentile(x, 95), good),
                        "start_median": _stat(np.median, start_distance.numpy()[np.asarray(measured, bool)])},
        "moved": _moved(raw, coefficients),
    }
    return FitOutcome(coefficients, kept.astype(np.float32), figures)


def _bridge(variables: list[torch.Tensor], measured: np.ndarray) -> None:
    """Unmeasured frames start the joint phase interpolated between their measured neighbours
    (frame by frame they had no data and stayed at the encoder's values)."""
    if measured.all() or not measured.any():
        return
    frames = np.arange(len(measured))
    with torch.no_grad():
        for v in variables:
            x = v.numpy()
            for column in range(x.shape[1]):
                x[~measured, column] = np.interp(frames[~measured], frames[measured], x[measured, column])


def _stat(f, x: np.ndarray) -> float | None:
    return round(float(f(x)), 3) if len(x) else None


def _rounded(parts: dict) -> dict:
    return {k: round(v, 4) if np.isfinite(v) else None for k, v in parts.items()}


def _moved(raw: dict, fitted: dict) -> dict:
    """How far the fit moved from the encoder, median over frames."""
    return {"global_deg": round(float(np.median(geodesic_degrees(raw["pose"][:, GLOBAL_ROTATION], fitted["pose"][:, GLOBAL_ROTATION]))), 3),
            "jaw_deg": round(float(np.median(geodesic_degrees(raw["pose"][:, JAW_ROTATION], fitted["pose"][:, JAW_ROTATION]))), 3),
            "exp_mae": round(float(np.median(np.abs(raw["exp"] - fitted["exp"]).mean(1))), 4)}
