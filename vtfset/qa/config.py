"""The render stage's settings, the recipe's [render] section (its table in docs/configuration.md).

Thresholds are the values past which a clip is flagged for a reviewer's attention. They were set on
the demo corpus (stand-in heads, where the fit is known to be good: every demo clip stays below them)
and on the kinds of failure the review is meant to catch: a head that slips off the face (landmark
error), a fit that shakes (jitter), faces too small to fit, weak or interpolated detections, and a
clip whose identity drifts.
"""

from __future__ import annotations

from dataclasses import field

from vtfset.settings import ConfigError, section, setting

from .flag import Flag

IMAGE_FORMATS = ("png", "jpeg")


@section
class FlagThresholds:
    """A QA metric past its threshold raises the flag of the same name (set on the demo corpus, where the
    fit is known to be good, and on the failures review is meant to catch)."""

    # About 1.9x the good real clips' 95th percentile (0.043) and half the smallest offset the flag is
    # tested on; at 0.06 the demo's clean clips sat at 0.72x of it (issue 39).
    landmark_error: float = setting(0.08, "mean over frames of the model's 5 points vs the detected ones, in face "
                                       "sizes", min=0.0, max=10.0)
    landmark_error_frame: float = setting(0.12, "one frame's landmark error that counts as a bad frame", min=0.0,
                                       max=10.0)
    bad_frame_share: float = setting(0.10, "share of bad frames that flags the clip", min=0.0, max=1.0)
    # 1.5x the most any good real clip read (0.0043 of 48; docs/qa-guide.md): 0.004 flagged 5 of them.
    jitter: float = setting(0.0065, "smoothed on-screen jitter of the model's 5 points, face sizes per frame^2",
                         min=0.0, max=10.0)
    face_size_px: float = setting(96.0, "median face box side in source pixels (below: flagged)", min=0.0, max=8192.0)
    detection_score: float = setting(0.85, "mean detector score over the clip (below: flagged)", min=0.0, max=1.0)
    interpolated_share: float = setting(0.35, "share of frames in detection gaps longer than the detector's stride",
                                     min=0.0, max=1.0)
    identity_spread: float = setting(0.25, "median absolute deviation of shape coefficients over the clip's frames",
                                  min=0.0, max=100.0)


@section
class RenderConfig:
    """QA renders: the fitted head over the crops on sampled frames, a contact sheet, a trajectory plot."""

    sample_frames: int = setting(8, "evenly spaced frames per clip on the contact sheet", min=0, max=1000)
    worst_frames: int = setting(4, "plus the worst frames by the per-frame QA score", min=0, max=1000)
    worst_min_gap_s: float = setting(0.25, "worst frames at least this far apart, so one bad moment is one frame",
                                  min=0.0, max=60.0)
    full_video: bool = setting(False, "also render every frame into an H.264 overlay video with the clip's audio "
                                   "(about 3x the stage's time)")
    image_format: str = setting("png", "frame panels and contact sheet", choices=("png", "jpeg"))
    jpeg_quality: int = setting(90, "JPEG quality", min=1, max=100)
    frame_images: bool = setting(True, "keep each sampled frame's three panels at full crop size")
    keep_displacement: bool = setting(False, "keep each sampled frame's UV displacement map as float EXR")
    sheet_panel_px: int = setting(224, "side of one panel on the contact sheet", min=16, max=2048)
    sheet_columns: int = setting(2, "sampled frames per row of the sheet (each three panels wide)", min=1, max=64)
    draw_landmarks: bool = setting(False, "draw Face Mesh's points (green) and the head's embedded ones where the "
                                          "fitted head puts them (red) on each sampled frame's overlay panel")
    overlay_alpha: float = setting(0.6, "opacity of the rendered head over the crop", min=0.0, max=1.0)
    detail_albedo: float = setting(0.5, "grey of the detail render (DECA shows detail on a grey head)", min=0.0,
                                max=1.0)
    detail_gain: float = setting(1.0, "displacement scale in the detail render (1 = the decoder's own metres)",
                              min=0.0, max=100.0)
    detail_subdivisions: int = setting(2, "each level splits every triangle in four, so vertices sample the "
                                       "displacement map finely", min=0, max=4)
    video_crf: int = setting(20, "H.264 quality of the overlay video", min=0, max=51)
    plot_dpi: int = setting(100, "resolution of the trajectory plot", min=20, max=600)
    thresholds: FlagThresholds = field(default_factory=FlagThresholds)

    def _check(self, where: str) -> None:
        if self.sample_frames + self.worst_frames == 0:
            raise ConfigError(f"{where}sample_frames, worst_frames: both 0, expected at least one frame to show")


def _render_flag(name: str, worse: str, meaning: str) -> Flag:
    return Flag(name, name, f"render.thresholds.{name}", worse, meaning)


# The render stage's own flags: each is judged by the QA metric of its name against the threshold
# of its name (FlagThresholds).
RENDER_FLAGS = (
    _render_flag("landmark_error", "above", "the fitted head's five points sit off the detected face (a head "
                                            "that slipped, a wrong camera)"),
    _render_flag("bad_frame_share", "above", "many single frames where the head sits off the face"),
    _render_flag("jitter", "above", "the fitted head trembles on screen from frame to frame"),
    _render_flag("face_size_px", "below", "the face is too small in the source to fit well"),
    _render_flag("detection_score", "below", "the face detector was unsure of the face over the clip"),
    _render_flag("interpolated_share", "above", "many frames bridged over detector misses"),
    _render_flag("identity_spread", "above", "the encoder's identity drifts over the clip's frames"),
)


def image_extension(image_format: str) -> str:
    """The file extension of render.image_format."""
    return "jpg" if image_format == "jpeg" else "png"
