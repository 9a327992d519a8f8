"""The figures and flags other stages measured on a clip, as the QA record shows them: the track's
second face and camera shake (in the clip's own entry), the crop's blur and frozen picture, the
mesh's audio-visual sync, the fit's residual and the agree stage's encoder agreement.

The render stage adds them to each clip's metrics and flags; `vtfset qa calibrate` reads them
straight from those stages' records on a workspace not yet rendered (a defect corpus run to the
crop stage, say).
"""

from __future__ import annotations


def upstream_flags(*results: dict) -> list[str]:
    """Every flag the given stage results raised, in order, each once."""
    out: list[str] = []
    for result in results:
        out += [f for f in result.get("flags", []) if f not in out]
    return out


def upstream_metrics(clip: dict, crop: dict, mesh: dict, fit: dict, agree: dict) -> dict:
    """The clip's figures from the track (its clip entry), crop, mesh, fit and agree results (an
    empty dict for a stage not run: its figures are None)."""
    sync = mesh.get("sync") or {}
    residual = fit.get("residual_px") or {}
    return {"sync_lag_ms": None if sync.get("lag_s") is None else round(1000 * sync["lag_s"], 1),
            "sync_correlation": sync.get("correlation"), "sync_confidence": sync.get("confidence"),
            "mouth_detail": mesh.get("mouth_detail"),
            "fit_residual_px": residual.get("median"),
            **{f"encoder_{k}_r": agree.get(k) for k in ("jaw", "yaw", "pitch")},
            **{k: clip.get(k) for k in ("second_face_share", "camera_shake")},
            **{k: crop.get(k) for k in ("blur", "frozen_s")}}


def upstream_record(clip: dict, crop: dict, mesh: dict, fit: dict, agree: dict) -> dict:
    """A clip's record as far as its stages ran, shaped like the render stage's (metrics, flags)."""
    return {"metrics": upstream_metrics(clip, crop, mesh, fit, agree),
            "flags": upstream_flags(clip, crop, mesh, fit, agree)}
