"""The trajectory plot of one clip: head rotation and jaw over time, raw against smoothed, with the
audio envelope beneath (so a reviewer sees whether the jaw moves with the speech)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vtfset.heads.layout import GLOBAL_ROTATION
from vtfset.pose import euler_degrees, jaw_degrees

RAW_STYLE = {"color": "0.6", "lw": 0.8, "label": "raw"}
SMOOTH_STYLE = {"color": "tab:blue", "lw": 1.4, "label": "smoothed"}


def audio_envelope(samples: np.ndarray, rate: int, times: np.ndarray) -> np.ndarray:
    """RMS of the audio over each frame's period (len(times) values), audio starting at times[0]."""
    if len(times) == 0:
        return np.zeros(0)
    period = np.median(np.diff(times)) if len(times) > 1 else 1 / 30
    edges = np.round((np.append(times, times[-1] + period) - times[0]) * rate).astype(int)
    edges = np.clip(edges, 0, len(samples))
    out = np.zeros(len(times))
    for k in range(len(times)):
        chunk = samples[edges[k]:edges[k + 1]]
        out[k] = float(np.sqrt(np.mean(chunk.astype(np.float64) ** 2))) if chunk.size else 0.0
    return out


def trajectory_plot(path: Path, title: str, times: np.ndarray, raw_pose: np.ndarray, smoothed_pose: np.ndarray,
                    envelope: np.ndarray | None, marked: list[int], dpi: int) -> Path:
    """Write the plot PNG (atomically); marked are the frame positions shown on the contact sheet."""
    t = times - times[0]
    raw_angles, smooth_angles = euler_degrees(raw_pose[:, GLOBAL_ROTATION]), euler_degrees(smoothed_pose[:, GLOBAL_ROTATION])
    rows = 5 if envelope is not None else 4
    import matplotlib  # loaded by the first plot, not by every process that imports QA

    matplotlib.use("Agg")  # no display: the render stage runs in workers and on servers
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.55 * rows + 0.6), sharex=True, layout="constrained")
    try:
        for ax, k, name in zip(axes, (1, 0, 2), ("yaw", "pitch", "roll")):
            ax.plot(t, raw_angles[:, k], **RAW_STYLE)
            ax.plot(t, smooth_angles[:, k], **SMOOTH_STYLE)
            ax.set_ylabel(f"{name} (deg)")
        axes[3].plot(t, jaw_degrees(raw_pose), **RAW_STYLE)
        axes[3].plot(t, jaw_degrees(smoothed_pose), **SMOOTH_STYLE)
        axes[3].set_ylabel("jaw (deg)")
        if envelope is not None:
            axes[4].fill_between(t, envelope, color="tab:green", alpha=0.5, lw=0)
            axes[4].set_ylabel("audio RMS")
        for ax in axes:
            ax.grid(True, lw=0.3, alpha=0.6)
            for m in marked:
                ax.axvline(t[m], color="tab:orange", lw=0.5, alpha=0.6)
        axes[0].legend(loc="upper right", fontsize=7, ncols=2, frameon=False)
        axes[-1].set_xlabel("time in clip (s); orange lines: frames on the contact sheet")
        fig.suptitle(title, fontsize=10)
        tmp = path.with_name(f".{path.stem}.partial.png")
        fig.savefig(tmp, dpi=dpi, format="png")
        tmp.replace(path)
    finally:
        plt.close(fig)
    return path
