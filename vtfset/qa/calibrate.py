"""`vtfset qa calibrate W`: every QA metric's distribution over a workspace's rendered clips, the
share of clips each flag catches, and thresholds at chosen percentiles as a recipe fragment.

Run it on a corpus of clips known to be good (your own, or the calibration set of docs/qa-guide.md):
a threshold at the 95th percentile of good clips flags about 1 in 20 of them. Whether a threshold
still catches the defects it is for is a separate question, answered by the injected-defect tests
(tests/test_qa_defects.py) and the table in docs/qa-guide.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce

import numpy as np


@dataclass(frozen=True)
class Threshold:
    metric: str  # key of the render record's metrics
    key: str  # the recipe key it is compared with
    worse: str  # "above" or "below": which side of the threshold flags
    flag: str
    scale: float = 1.0  # metric units per recipe unit (sync_lag_ms against sync.max_offset_s)
    absolute: bool = False  # compared by its size (a lag either way)


THRESHOLDS = (
    Threshold("landmark_error", "render.thresholds.landmark_error", "above", "landmark_error"),
    Threshold("bad_frame_share", "render.thresholds.bad_frame_share", "above", "bad_frame_share"),
    Threshold("jitter", "render.thresholds.jitter", "above", "jitter"),
    Threshold("face_size_px", "render.thresholds.face_size_px", "below", "face_size_px"),
    Threshold("detection_score", "render.thresholds.detection_score", "below", "detection_score"),
    Threshold("interpolated_share", "render.thresholds.interpolated_share", "above", "interpolated_share"),
    Threshold("identity_spread", "render.thresholds.identity_spread", "above", "identity_spread"),
    Threshold("sync_correlation", "sync.min_correlation", "below", "no_av_sync"),
    Threshold("sync_confidence", "sync.min_confidence", "below", "no_av_sync"),
    Threshold("sync_lag_ms", "sync.max_offset_s", "above", "av_offset", scale=1000.0, absolute=True),
    Threshold("mouth_detail", "mesh.min_mouth_detail", "below", "mouth_occluded"),
    Threshold("blur", "crop.max_blur", "above", "blurred_face"),
    Threshold("frozen_s", "crop.max_frozen_s", "above", "frozen_picture"),
    Threshold("camera_shake", "track.max_camera_shake", "above", "camera_shake"),
    Threshold("second_face_share", "track.max_second_face_share", "above", "second_face"),
    Threshold("fit_residual_px", "fit.max_residual_px", "above", "fit_residual_high"),
    Threshold("encoder_jaw_r", "agree.min_jaw_correlation", "below", "encoder_jaw_disagrees"),
    Threshold("encoder_yaw_r", "agree.min_yaw_correlation", "below", "encoder_pose_disagrees"),
    Threshold("encoder_pitch_r", "agree.min_pitch_correlation", "below", "encoder_pose_disagrees"),
)
PERCENTILES = (5, 10, 50, 90, 95)


def _current(config, key: str):
    return reduce(getattr, key.split("."), config)


def calibrate(records: dict[str, dict], config, percentile: float = 95.0) -> dict:
    """records: {clip: the render stage's result}. Returns metrics, flags and suggestions."""
    metrics, suggestions = {}, {}
    for t in THRESHOLDS:
        values = [r["metrics"].get(t.metric) for r in records.values()]
        values = np.array([abs(v) if t.absolute else v for v in values if v is not None], dtype=np.float64)
        current = _current(config, t.key)
        row = {"key": t.key, "flag": t.flag, "worse": t.worse, "clips": int(len(values)), "threshold": current,
               "threshold_in_metric_units": current * t.scale}
        if len(values):
            row.update({f"p{p}": round(float(np.percentile(values, p)), 4) for p in PERCENTILES})
            past = values > current * t.scale if t.worse == "above" else values < current * t.scale
            row["past_threshold"] = round(float(past.mean()), 3)
            if values.max() > values.min():  # every clip alike (all 0, say) gives no threshold to set
                at = np.percentile(values, percentile if t.worse == "above" else 100 - percentile) / t.scale
                suggestions[t.key] = float(f"{at:.3g}")
        metrics[t.metric] = row
    flags: dict[str, int] = {}
    for record in records.values():
        for flag in record.get("flags", []):
            flags[flag] = flags.get(flag, 0) + 1
    return {"clips": len(records), "percentile": percentile, "metrics": metrics,
            "flags": {f: {"clips": n, "share": round(n / len(records), 3)} for f, n in sorted(flags.items())},
            "suggested": suggestions}


def fragment(report: dict, workdir: str) -> str:
    """The suggestions as TOML to paste into a recipe, by section."""
    lines = [f"# vtfset qa calibrate {workdir}: {report['clips']} clips, thresholds at the "
             f"{report['percentile']:g}th percentile (the {100 - report['percentile']:g}th where lower is worse)"]
    sections: dict[str, list[str]] = {}
    for key, value in report["suggested"].items():
        section, name = key.rsplit(".", 1)
        sections.setdefault(section, []).append(f"{name} = {value!r}")
    for section, entries in sections.items():
        lines += ["", f"[{section}]", *entries]
    return "\n".join(lines) + "\n"


def format_report(report: dict) -> str:
    head = f"{'metric':<20} {'clips':>5} " + " ".join(f"{'p' + str(p):>8}" for p in PERCENTILES) + \
           f" {'threshold':>10} {'past it':>8}  flag"
    lines = [head]
    for metric, row in report["metrics"].items():
        if not row["clips"]:
            lines.append(f"{metric:<20} {0:>5}  (not measured on any clip)")
            continue
        lines.append(f"{metric:<20} {row['clips']:>5} " + " ".join(f"{row['p' + str(p)]:>8.4g}" for p in PERCENTILES) +
                     f" {row['threshold_in_metric_units']:>10.4g} {row['past_threshold']:>8.0%}  {row['flag']}")
    lines.append("(the threshold in the metric's units; a metric equal on every clip gets no suggestion)")
    lines.append("")
    lines.append("flags raised: " + (", ".join(f"{f} {v['clips']}/{report['clips']} ({v['share']:.0%})"
                                             for f, v in report["flags"].items()) or "none"))
    return "\n".join(lines)
