"""The probe stage: the media facts of one video, read with PyAV.

In-the-wild downloads lie about themselves: containers report an average rate while the stream is
variable rate, phones store rotation as metadata, and some "videos" have no video stream at all. The
probe records what later stages need to decide how to decode: duration, average and real frame rate
(and, with scan_packets, the rate measured from packet timestamps), size, rotation, audio streams and
codecs. A file that cannot be read as a video fails with a reason instead of crashing the run.
"""

from __future__ import annotations

import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..lazy import lazy_module
from ..runner import Budget, ConfigView, Item, ItemError, Result, Stage, StageRefused
from ..settings import section, setting

av = lazy_module("av")


@section
class ProbeConfig:
    scan_packets: bool = setting(
        True, "demux every video packet to count frames and measure the real frame rate "
              "(finds variable frame rate sources; costs one pass over the file without decoding)")
    decode_check: bool = setting(True, "decode the first video frame, so an undecodable stream fails here")
    # What a run writes into its workspace (render.full_video off), measured on the 21 real
    # calibration clips (0.46 MB/s to smooth, 9.1 MB per clip rendered; the 12 held-out: 0.42 and
    # 9.1) and the demo's shard and stats stages (0.2 MB/s): the disk check's estimate. They never
    # change a result, so (as `speed` keys) they stay out of the fingerprint.
    workspace_mb_per_second: float = setting(0.65, "workspace megabytes a run writes per second of source video "
                                                   "(for the free-space check; 0 turns the check off)",
                                             min=0.0, max=1e6, speed=True)
    workspace_mb_per_video: float = setting(11.0, "workspace megabytes a run writes per video besides that (its "
                                                  "clips' QA sheets and frames)", min=0.0, max=1e6, speed=True)


VERSION = "1"


def _rate(r: Fraction | None) -> float | None:
    return float(r) if r else None


def _scan_video_packets(container: av.container.InputContainer, stream: av.video.stream.VideoStream) -> dict:
    """Frame count and rate from presentation timestamps, demuxing only (no decode)."""
    pts = [p.pts for p in container.demux(stream) if p.pts is not None and p.size > 0]
    if not pts:
        return {"frames": 0, "measured_fps": None, "variable_frame_rate": None}
    t = np.sort(np.asarray(pts, dtype=np.float64)) * float(stream.time_base)
    steps = np.diff(t)
    measured = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else None
    # A constant-rate stream's steps agree to timestamp rounding; 10% of the median step is far above it.
    vfr = bool(len(steps) and np.ptp(steps) > 0.1 * np.median(steps))
    return {"frames": len(t), "measured_fps": measured, "variable_frame_rate": vfr,
            "first_pts_s": float(t[0]), "last_pts_s": float(t[-1])}


def probe_file(path: str | Path, scan_packets: bool = True, decode_check: bool = True) -> dict:
    path = str(path)
    if not Path(path).is_file():
        raise ItemError("missing_file", f"{path}: the file is gone (listed in the manifest, not on disk)")
    if Path(path).stat().st_size == 0:
        raise ItemError("empty_file", f"{path}: the file is empty (0 bytes)")
    try:
        container = av.open(path)
    except av.error.InvalidDataError as e:
        raise ItemError("not_a_video", f"{path}: not a readable media file ({e})") from None
    except av.error.FFmpegError as e:
        raise ItemError("unreadable", f"{path}: cannot open ({e})") from None
    with container:
        if not container.streams.video:
            kinds = sorted({s.type for s in container.streams}) or ["none"]
            raise ItemError("no_video_stream", f"{path}: no video stream (streams: {', '.join(kinds)})")
        v = container.streams.video[0]
        cc = v.codec_context
        facts = {
            "format": container.format.name,
            "duration_s": container.duration / av.time_base if container.duration else None,
            "size_bytes": Path(path).stat().st_size,
            "video": {
                "index": v.index, "codec": cc.name, "pix_fmt": cc.pix_fmt, "width": cc.width, "height": cc.height,
                "avg_fps": _rate(v.average_rate), "real_fps": _rate(v.base_rate), "guessed_fps": _rate(v.guessed_rate),
                "declared_frames": v.frames or None, "time_base": str(v.time_base),
                "stream_duration_s": float(v.duration * v.time_base) if v.duration else None,
                "bit_rate": cc.bit_rate or None, "rotation": 0,
            },
            "audio": [{
                "index": a.index, "codec": a.codec_context.name, "sample_rate": a.sample_rate,
                "channels": a.codec_context.channels, "layout": a.layout.name,
                "duration_s": float(a.duration * a.time_base) if a.duration else None,
            } for a in container.streams.audio],
        }
        if decode_check:
            try:
                frame = next(container.decode(v), None)
            except av.error.FFmpegError as e:
                raise ItemError("undecodable", f"{path}: the video stream does not decode ({e})") from None
            if frame is None:
                raise ItemError("no_frames", f"{path}: the video stream has no decodable frame")
            # Rotation lives in the stream's display matrix, which PyAV exposes on decoded frames.
            facts["video"]["rotation"] = int(frame.rotation)
            container.seek(0)
        if scan_packets:
            try:
                facts["video"].update(_scan_video_packets(container, v))
            except av.error.FFmpegError as e:
                raise ItemError("truncated", f"{path}: demuxing failed part-way ({e})") from None
    if facts["duration_s"] is None:
        facts["duration_s"] = facts["video"]["stream_duration_s"]
    return facts


def run(item: Item, inputs: dict[str, Result], config: ConfigView, out: Path, budget: Budget) -> dict:
    return probe_file(item.video.path, config.probe.scan_packets, config.probe.decode_check)


def check(config: ConfigView, videos: list, root: Path) -> None:
    """Refuse, before any media work, a run whose workspace disk cannot hold what it will write:
    the new videos' durations (their containers' headers; a file that does not open counts as
    nothing here and fails in the probe) at the measured megabytes per second and per video."""
    cfg = config.probe
    if cfg.workspace_mb_per_second == 0 and cfg.workspace_mb_per_video == 0:
        return
    probed = {p.parent.name for p in (root / "probe").glob("*/record.json")}
    new = [v for v in videos if v.video_id not in probed]
    if not new:
        return
    seconds = sum(_header_seconds(v.path) for v in new)
    needed = (seconds * cfg.workspace_mb_per_second + len(new) * cfg.workspace_mb_per_video) * 1e6
    root.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(root).free
    if needed > free:
        raise StageRefused(f"probe: {root}: the run's {len(new)} new video(s) ({seconds / 3600:.2f} h) need about "
                           f"{needed / 1e9:.1f} GB of workspace ({cfg.workspace_mb_per_second:g} MB per second and "
                           f"{cfg.workspace_mb_per_video:g} MB per video), and its disk has {free / 1e9:.1f} GB free; "
                           "free space or choose a --workdir on a larger disk")


def _header_seconds(path: str) -> float:
    try:
        with av.open(str(path)) as container:
            return max(container.duration or 0, 0) / 1e6  # microseconds, as FFmpeg stores it
    except Exception:  # noqa: BLE001 - unreadable files fail in the probe itself, with their reason
        return 0.0


STAGE = Stage(name="probe", version=VERSION, run=run, settings=ProbeConfig, check=check)
