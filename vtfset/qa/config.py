"""The render stage's settings, every default in one place (the lead moves this into vtfset/config.py).

Thresholds are the values past which a clip is flagged for a reviewer's attention. They were set on
the demo corpus (stand-in heads, where the fit is known to be good: every demo clip stays below them)
and on the kinds of failure the review is meant to catch: a head that slips off the face (landmark
error), a fit that shakes (jitter), faces too small to fit, weak or interpolated detections, and a
clip whose identity drifts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

IMAGE_FORMATS = ("png", "jpeg")


@dataclass(frozen=True)
class FlagThresholds:
    """A metric past its threshold raises the flag of the same name."""

    landmark_error: float = 0.06  # mean over frames, model 5 points vs detected, in face sizes
    landmark_error_frame: float = 0.12  # one frame's error that counts as a bad frame ...
    bad_frame_share: float = 0.10  # ... and the share of such frames that flags the clip
    jitter: float = 0.004  # smoothed on-screen jitter of the model's 5 points, in face sizes per frame^2
    face_size_px: float = 96.0  # median face box side in source pixels (below: flagged)
    detection_score: float = 0.85  # mean detector score over the clip (below: flagged)
    interpolated_share: float = 0.35  # share of frames the tracker interpolated between detections
    identity_spread: float = 0.25  # median absolute deviation of shape coefficients over frames


@dataclass(frozen=True)
class RenderConfig:
    sample_frames: int = 8  # evenly spaced frames per clip on the contact sheet
    worst_frames: int = 4  # plus the worst frames by the per-frame QA score
    worst_min_gap_s: float = 0.25  # worst frames at least this far apart, so one bad moment is one frame
    full_video: bool = False  # also render every frame into an H.264 overlay video with the clip's audio
    image_format: str = "png"  # png or jpeg, for frame panels and the contact sheet
    jpeg_quality: int = 90
    frame_images: bool = True  # keep each sampled frame's three panels at full crop size
    keep_displacement: bool = False  # keep each sampled frame's UV displacement map as float EXR
    sheet_panel_px: int = 224  # side of one panel on the contact sheet
    sheet_columns: int = 2  # sampled frames per row of the sheet (each is three panels wide)
    overlay_alpha: float = 0.6  # opacity of the rendered head over the crop
    detail_albedo: float = 0.5  # grey of the detail render (DECA shows detail on a grey head); brighter saturates
    detail_gain: float = 1.0  # displacement scale in the detail render (1 = the decoder's own metres)
    detail_subdivisions: int = 2  # each level splits every triangle in four, so vertices sample the map finely
    video_crf: int = 20
    plot_dpi: int = 100
    thresholds: FlagThresholds = field(default_factory=FlagThresholds)

    def __post_init__(self) -> None:
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"render.image_format = {self.image_format!r}: expected one of {', '.join(IMAGE_FORMATS)}")
        for name in ("sample_frames", "worst_frames", "detail_subdivisions"):
            if getattr(self, name) < 0:
                raise ValueError(f"render.{name} = {getattr(self, name)}: expected 0 or more")
        if self.sample_frames + self.worst_frames == 0:
            raise ValueError("render.sample_frames and render.worst_frames are both 0: no frame to show")
        if not 0.0 <= self.overlay_alpha <= 1.0:
            raise ValueError(f"render.overlay_alpha = {self.overlay_alpha}: expected a value in [0, 1]")
        if self.sheet_columns < 1 or self.sheet_panel_px < 16:
            raise ValueError("render.sheet_columns must be 1 or more and render.sheet_panel_px 16 or more")


def image_extension(image_format: str) -> str:
    """The file extension of render.image_format."""
    return "jpg" if image_format == "jpeg" else "png"
