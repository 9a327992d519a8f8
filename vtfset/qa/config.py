"""The render stage's settings (vtfset/config.py holds them with every other default).

Thresholds are the values past which a clip is flagged for a reviewer's attention. They were set on
the demo corpus (stand-in heads, where the fit is known to be good: every demo clip stays below them)
and on the kinds of failure the review is meant to catch: a head that slips off the face (landmark
error), a fit that shakes (jitter), faces too small to fit, weak or interpolated detections, and a
clip whose identity drifts.
"""

from __future__ import annotations

# The render stage's settings are the recipe's [render] section, with every other default.
from vtfset.config import FlagThresholds, RenderConfig  # noqa: E402,F401 - re-exported

IMAGE_FORMATS = ("png", "jpeg")


def image_extension(image_format: str) -> str:
    """The file extension of render.image_format."""
    return "jpg" if image_format == "jpeg" else "png"
