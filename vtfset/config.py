"""Typed pipeline configuration: the defaults of every section, recipes in pipelines/*.toml override them.

The sections written here are the older stages'; a stage may declare its own section beside its code
(`Stage.settings`), and `assemble` joins both into the recipe's PipelineConfig.

A recipe is a TOML file with one table per section. Loading refuses unknown keys, wrong types and
out-of-range values with the file, the dotted key, the value and what was expected, so a typo never
silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .settings import ConfigError, setting
from .smoothing import GROUPS as SMOOTHED_GROUPS

if TYPE_CHECKING:  # assembled in the stage registry, which imports this module's callers
    from .stages import PipelineConfig


@dataclass(frozen=True)
class RunnerConfig:
    workers: int = setting(0, "worker processes of the local executor; 0 = one per CPU core", min=0, max=1024,
                        speed=True)
    retries: int = setting(0, "extra attempts for an item that fails with an unexpected error", min=0, max=10)


@dataclass(frozen=True)
class ProbeConfig:
    scan_packets: bool = setting(
        True, "demux every video packet to count frames and measure the real frame rate "
              "(finds variable frame rate sources; costs one pass over the file without decoding)")
    decode_check: bool = setting(True, "decode the first video frame, so an undecodable stream fails here")


@dataclass(frozen=True)
class MediaConfig:
    """The recipe's normalisation targets (the paper: 512x512 faces, 30 fps, 16 kHz audio)."""

    fps: float = setting(30.0, "frame rate every clip is resampled to", min=1.0, max=240.0)
    sample_rate: int = setting(16000, "audio sample rate of every clip (mono)", min=8000, max=96000)
    crop_size: int = setting(512, "side of the square face crop in pixels", min=64, max=2048)
    max_repeat_s: float = setting(0.5, "longest a source frame may be repeated to fill a gap in its timestamps; "
                                    "frames further into a gap are in no clip (reason timestamp_gap)",
                               min=0.0, max=60.0)
    max_repeated_share: float = setting(0.6, "drop a clip whose frames are mostly repeats of the frame before "
                                          "(reason mostly_repeated: a slide show or a frozen stream)",
                                     min=0.0, max=1.0)
    max_padded_audio_share: float = setting(0.5, "drop a clip whose audio is mostly silence padded in where the "
                                              "source has none (reason mostly_padded_audio)", min=0.0, max=1.0)


@dataclass(frozen=True)
class TrackConfig:
    """Shot cuts, face detection and tracking, and clip segmentation (the track stage)."""

    require_audio: bool = setting(True, "drop a video without an audio stream (reason no_audio)")
    detect_max_side: int = setting(640, "frames are scaled to at most this many pixels on their long side "
                                     "for detection", min=64, max=4096)
    detect_stride: int = setting(5, "run the detector on every n-th frame; frames between are interpolated",
                              min=1, max=60)
    detect_score: float = setting(0.5, "RetinaFace score below which a detection is discarded", min=0.0, max=1.0)
    nms_iou: float = setting(0.4, "non-maximum suppression overlap of the detector", min=0.0, max=1.0)
    link_iou: float = setting(0.3, "box overlap that links a detection to a track", min=0.0, max=1.0)
    link_landmarks: float = setting(0.5, "mean landmark distance (in face sizes) that still links a detection "
                                      "when the boxes do not overlap enough", min=0.0, max=5.0)
    max_gap_s: float = setting(0.5, "longest run of missed detections a track survives (interpolated)",
                            min=0.0, max=10.0)
    shot_threshold: float = setting(30.0, "mean HSV change (0-255) between consecutive frames that marks a cut",
                                 min=1.0, max=255.0)
    min_shot_s: float = setting(0.5, "shortest shot; a cut sooner after the last one is ignored (flashes)",
                             min=0.0, max=60.0)
    keep: str = setting("dominant", "which tracks become clips: the dominant speaker of each shot "
                                 "(longest x largest) or all", choices=("dominant", "all"))
    min_face_px: float = setting(128.0, "smallest face (mean box side, source pixels) a clip frame may have",
                              min=0.0, max=8192.0)
    min_score: float = setting(0.8, "lowest detection score a clip frame may have", min=0.0, max=1.0)
    follow_camera: bool = setting(True, "add the camera's shake (phase correlation between frames) to the boxes "
                                     "interpolated between detections (vtfset/media/motion.py)")
    min_clip_s: float = setting(2.0, "shortest clip (the paper's sentences)", min=0.1, max=600.0)
    max_clip_s: float = setting(20.0, "longest clip; longer runs are split evenly", min=0.1, max=600.0)
    second_face_ratio: float = setting(0.4, "another face at least this x the clip's face side, on the same detector "
                                            "frame, counts as a second face", min=0.0, max=10.0)
    max_second_face_share: float = setting(0.2, "share of the clip's detector frames with a second face above which "
                                                "the clip is flagged second_face", min=0.0, max=1.0)
    max_camera_shake: float = setting(0.03, "camera path's mean second difference over the clip's source frames, in "
                                            "face sizes, above which the clip is flagged camera_shake", min=0.0,
                                      max=10.0)

    def _check(self, where: str) -> None:
        if self.max_clip_s < self.min_clip_s:
            raise ConfigError(f"{where}max_clip_s: got {self.max_clip_s}, expected >= min_clip_s ({self.min_clip_s})")


@dataclass(frozen=True)
class CropConfig:
    """The 512x512 face crops, their transforms, landmarks and audio (the crop stage)."""

    box_scale: float = setting(1.25, "crop side = mean face-box side x this (DECA's bbox mode)", min=0.5, max=4.0)
    centre_shift: float = setting(0.12, "crop centre moved down by this x the mean side (DECA)", min=-1.0, max=1.0)
    smooth_s: float = setting(0.2, "Gaussian sigma (seconds) smoothing the crop centre and size over time",
                           min=0.0, max=5.0)
    follow: float = setting(0.012, "high-frequency box motion (crop sides) above which the crop's smoothing narrows, "
                                "so it follows camera shake; 0 = always crop.smooth_s (docs/media.md)", min=0.0,
                         max=1.0)
    interpolation: str = setting("linear", "warp interpolation (DECA crops bilinearly; OpenCV's cubic warp is "
                                        "about 10x slower)", choices=("linear", "cubic", "lanczos"))
    crf: int = setting(18, "H.264 quality of the crop video (lower is better)", min=0, max=51)
    preset: str = setting("veryfast", "x264 speed preset", choices=("ultrafast", "superfast", "veryfast", "faster",
                                                                  "fast", "medium", "slow"))
    blur_face_px: int = setting(96, "the face is scaled to this side before its blur is measured, so blur is judged "
                                    "in face sizes", min=16, max=1024)
    blur_every: int = setting(10, "measure the blur on every n-th source frame of the clip", min=1, max=1000)
    max_blur: float = setting(0.65, "median blur of the face (Crete et al., 0 sharp to 1 blurred) above which the "
                                    "clip is flagged blurred_face", min=0.0, max=1.0)
    frozen_change: float = setting(0.3, "mean grey-level change of the face between source frames below which the "
                                        "picture counts as frozen", min=0.0, max=255.0)
    max_frozen_s: float = setting(0.25, "longest frozen span (seconds of source time) above which the clip is "
                                        "flagged frozen_picture", min=0.0, max=600.0)


@dataclass(frozen=True)
class MeshConfig:
    """Dense face landmarks (MediaPipe Face Mesh) on every crop frame and the mouth opening (the mesh stage)."""

    crop_margin: float = setting(1.2, "the first frame's mesh input is a square of the crop's side x this about its "
                                   "centre (Face Mesh wants ~1.5 face boxes; the crop is 1.25)", min=0.5, max=3.0)
    min_presence: float = setting(0.5, "Face Mesh's face presence below which a frame's tracked region restarts from "
                                    "the crop; still below: the frame counts as unmeasured", min=0.0, max=1.0)
    max_unmeasured_share: float = setting(0.5, "drop a clip (reason no_face_mesh) when more of its frames than this "
                                            "have no face by Face Mesh", min=0.0, max=1.0)
    threads: int = setting(1, "LiteRT threads per worker (one 192x192 face is ~2 ms on one core)", min=1, max=64,
                        speed=True)
    mouth_detail_every: int = setting(5, "measure the mouth's detail on every n-th crop frame", min=1, max=1000)
    min_mouth_detail: float = setting(0.8, "the mouth's mean edge strength over the face's, below which the clip is "
                                           "flagged mouth_occluded (an open mouth's lips and teeth have more edges "
                                           "than the face on average: 1.2-2.2 on 21 real clips)", min=0.0, max=100.0)


# Sync thresholds, from the leave-one-out check on the real calibration clips (docs/qa-guide.md,
# `vtfset qa sync-model`): in-sync clips' peaks and confidences against those with another clip's audio.
MIN_CORRELATION = 0.15
MIN_CONFIDENCE = 1.0
MAX_OFFSET_S = 0.134  # four frames at 30 fps: in-sync real clips read up to about +-3.8


@dataclass(frozen=True)
class SyncConfig:
    """Audio-visual sync: the lips' shape against the audio through a learned CCA (the mesh stage;
    docs/media.md). Thresholds set on the real calibration set, leave-one-out (docs/qa-guide.md)."""

    model: str = setting("real", "\"real\" (bundled, trained on real calibration clips), \"synthetic\" (bundled, "
                                 "trained on the stand-in head's corpus) or a file from `vtfset qa sync-model --out`")
    max_lag_s: float = setting(0.5, "lags searched, +- seconds", min=0.05, max=5.0)
    envelope_s: float = setting(0.02, "window of the audio's RMS envelope kept in mesh.npz for plots, seconds",
                                min=0.005, max=1.0)
    min_overlap_s: float = setting(1.0, "fewest seconds of overlap a lag's correlation needs", min=0.1, max=60.0)
    min_correlation: float = setting(MIN_CORRELATION, "peak below which the clip has no sync (flag no_av_sync)",
                                     min=-1.0, max=1.0)
    min_confidence: float = setting(MIN_CONFIDENCE, "peak over the curve's median in robust spreads below which "
                                                    "the clip has no sync (flag no_av_sync)", min=0.0, max=100.0)
    max_offset_s: float = setting(MAX_OFFSET_S, "a best lag further from 0 flags av_offset", min=0.0, max=5.0)
    action: str = setting("keep", "a flagged clip is kept with its flag, or dropped (ItemError with the flag as its "
                                  "reason)", choices=("keep", "drop"))


@dataclass(frozen=True)
class AgreeConfig:
    """The encoder against Face Mesh: jaw vs mouth opening, yaw/pitch vs the mesh's head pose (the agree stage)."""

    min_jaw_correlation: float = setting(0.3, "the shipped jaw's correlation with the mesh's mouth opening below which "
                                              "the clip is flagged encoder_jaw_disagrees (21 real clips: p10 0.33, "
                                              "median 0.79; a frozen jaw reads 0)", min=-1.0, max=1.0)
    min_yaw_correlation: float = setting(0.5, "yaw's correlation with the mesh's head pose below which the clip is "
                                           "flagged encoder_pose_disagrees", min=-1.0, max=1.0)
    min_pitch_correlation: float = setting(0.2, "the same for pitch, lower because the mesh's pitch rests on its depth "
                                             "estimate (r 0.33-0.91 on genuine synthetic clips)", min=-1.0, max=1.0)
    min_mouth_spread: float = setting(0.01, "the mesh's mouth opening must vary this much (std, in eye distances) for "
                                         "the jaw to be judged", min=0.0, max=1.0)
    min_angle_spread_deg: float = setting(3.0, "the mesh's yaw / pitch must vary this much (std, degrees) to be judged "
                                            "(its pitch wanders ~2.5 degrees on a still synthetic head)",
                                       min=0.0, max=90.0)


@dataclass(frozen=True)
class EncodeConfig:
    pack: str = setting("standin", "model pack: 'standin' (bundled) or a pack folder, relative to the recipe file",
                     path_unless=("standin",))
    batch_size: int = setting(32, "frames per encoder batch", min=1, max=4096, speed=True)
    precision: str = setting("auto", "auto: int8 where the pack has a quantised encoder (`vtfset models quantize`) "
                                  "and the CPU has VNNI or AMX, else fp32; fp32; int8; fp16 for a GPU (the fp32 "
                                  "encoder converted at load; slower than fp32 on a CPU)",
                          choices=("auto", "fp32", "int8", "fp16"))
    threads: int = setting(0, "onnxruntime threads per worker; 0 = the cores divided among the workers",
                        min=0, max=256, speed=True)


@dataclass(frozen=True)
class SmoothConfig:
    """The paper smooths each frame t with a weighted average of frames t-3..t."""

    offsets: list = setting([-3, -2, -1, 0], "frame offsets of the window relative to t (integers)")
    weights: list = setting([0.1, 0.2, 0.3, 0.4], "weight of each offset (normalised over the frames a clip has)")
    # Per-group weights over the same offsets; empty = `weights`.
    weights_global: list = setting([], "weights for the global rotation (empty: smooth.weights)")
    # The jaw moves at the syllable rate, and a causal window's lag costs it more than its noise
    # reduction gains (docs/benchmarks.md): by default it is left as the encoder gives it.
    weights_jaw: list = setting([0.0, 0.0, 0.0, 1.0], "weights for the jaw rotation (empty: smooth.weights)")
    weights_exp: list = setting([], "weights for the expression (empty: smooth.weights)")
    weights_detail: list = setting([], "weights for the detail code (empty: smooth.weights)")
    weights_cam: list = setting([], "weights for the camera (empty: smooth.weights)")
    weights_light: list = setting([], "weights for the light (empty: smooth.weights)")
    centred: bool = setting(False, "mirror the window into a zero-lag one (t-3..t+3 for the default)")
    method: str = setting("weighted", "the paper's weighted window, or Savitzky-Golay for comparison",
                       choices=("weighted", "savgol"))
    savgol_length: int = setting(7, "Savitzky-Golay window length in frames (odd)", min=3, max=301)
    savgol_order: int = setting(2, "Savitzky-Golay polynomial order", min=0, max=10)
    groups: list = setting(list(SMOOTHED_GROUPS), "parameter groups to smooth", choices=SMOOTHED_GROUPS)

    def weights_for(self, group: str) -> list:
        return getattr(self, f"weights_{group}") or self.weights

    def _check(self, where: str) -> None:
        if any(not isinstance(o, int) for o in self.offsets):
            raise ConfigError(f"{where}offsets: got {self.offsets}, expected integer frame offsets")
        if len(set(self.offsets)) != len(self.offsets):
            raise ConfigError(f"{where}offsets: got {self.offsets}, expected each offset once")
        if self.savgol_length % 2 == 0:
            raise ConfigError(f"{where}savgol_length: got {self.savgol_length}, expected an odd length")
        if self.savgol_order >= self.savgol_length:
            raise ConfigError(f"{where}savgol_order: got {self.savgol_order}, expected below savgol_length "
                              f"({self.savgol_length})")
        for key in ("weights", *(f"weights_{group}" for group in SMOOTHED_GROUPS)):
            weights = getattr(self, key)
            if key != "weights" and not weights:
                continue
            if len(self.offsets) != len(weights) or not self.offsets:
                raise ConfigError(f"{where}{key}: got {len(weights)} weights for {len(self.offsets)} offsets, "
                                  "expected one weight per offset")
            if any(w < 0 for w in weights) or not 0 < sum(weights) < math.inf:
                raise ConfigError(f"{where}{key}: got {weights}, expected non-negative weights with a positive sum")


@dataclass(frozen=True)
class FlagThresholds:
    """A QA metric past its threshold raises the flag of the same name (set on the demo corpus, where the
    fit is known to be good, and on the failures review is meant to catch)."""

    landmark_error: float = setting(0.06, "mean over frames of the model's 5 points vs the detected ones, in face "
                                       "sizes", min=0.0, max=10.0)
    landmark_error_frame: float = setting(0.12, "one frame's landmark error that counts as a bad frame", min=0.0,
                                       max=10.0)
    bad_frame_share: float = setting(0.10, "share of bad frames that flags the clip", min=0.0, max=1.0)
    jitter: float = setting(0.004, "smoothed on-screen jitter of the model's 5 points, face sizes per frame^2",
                         min=0.0, max=10.0)
    face_size_px: float = setting(96.0, "median face box side in source pixels (below: flagged)", min=0.0, max=8192.0)
    detection_score: float = setting(0.85, "mean detector score over the clip (below: flagged)", min=0.0, max=1.0)
    interpolated_share: float = setting(0.35, "share of frames in detection gaps longer than the detector's stride",
                                     min=0.0, max=1.0)
    identity_spread: float = setting(0.25, "median absolute deviation of shape coefficients over the clip's frames",
                                  min=0.0, max=100.0)


@dataclass(frozen=True)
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


@dataclass(frozen=True)
class IdentityConfig:
    """A subject's identity (shape, tex) from all its clips, and clips far from it flagged."""

    flag_distance: float = setting(4.0, "flag a clip whose identity lies this many within-subject spreads from its "
                                     "subject's (a wrong person or a mislabelled row)", min=0.0, max=1000.0)
    spread_floor: float = setting(0.05, "the within-subject spread never counts as smaller than this (coefficient "
                                     "units), so near-identical clips do not flag rounding noise", min=0.0, max=10.0)
    min_clips: int = setting(3, "fewest clips a subject needs before any is flagged (the median must outvote one)",
                          min=2, max=1000)


@dataclass(frozen=True)
class SplitConfig:
    """Subject-disjoint train / val / test, deterministic from the subject ids and the seed; the
    manifest's `split` column pins a subject."""

    train: float = setting(0.8, "share of the dataset in the train split", min=0.0, max=1.0)
    val: float = setting(0.1, "share in the val split", min=0.0, max=1.0)
    test: float = setting(0.1, "share in the test split", min=0.0, max=1.0)
    seed: int = setting(0, "seed of the subjects' order", min=0, max=2**31 - 1)
    balance: str = setting("hours", "what the shares measure", choices=("hours", "clips", "subjects"))

    def ratios(self) -> dict[str, float]:
        return {"train": self.train, "val": self.val, "test": self.test}

    def _check(self, where: str) -> None:
        if self.train + self.val + self.test <= 0:
            raise ConfigError(f"{where}train, val, test: got {self.ratios()}, expected a positive sum")


@dataclass(frozen=True)
class ShardConfig:
    """WebDataset shards per split (format: docs/data-format.md)."""

    # WebDataset's authors suggest 100 MB to 1 GB: large enough for sequential reads, small enough
    # to shuffle and to split across nodes and workers.
    target_bytes: int = setting(256 * 2**20, "a shard is closed before a sample would take it past this size",
                             min=2**16, max=2**40)
    max_samples: int = setting(0, "most samples in one shard; 0 = no limit", min=0, max=10**9)
    order_seed: int = setting(0, "seed of the order clips are laid into shards (a shard mixes subjects; a rebuild "
                              "gives the same bytes)", min=0, max=2**31 - 1)
    include_unreviewed: bool = setting(True, "clips no reviewer decided on enter the shards (rejected ones never do)")
    include_video: bool = setting(False, "add each clip's 512 crops as <key>.mp4")
    audio_format: str = setting("flac", "audio member of each sample", choices=("flac", "wav"))


@dataclass(frozen=True)
class StatsConfig:
    """The dataset's statistics: the paper's Table 1 row, per-split counts, histograms."""

    dataset_name: str = setting("vtfset dataset", "the dataset's name in Table 1 and on its card")
    moving_degrees: float = setting(1.0, "a clip moves its jaw / head when the rotation spans at least this (degrees)",
                                 min=0.0, max=180.0)
    moving_detail: float = setting(1e-3, "a clip has detail motion when its detail code's std over frames averages "
                                      "at least this", min=0.0, max=10.0)
    histogram_bins: int = setting(20, "bins of the histograms", min=2, max=1000)


# The recipe's sections that config.py itself declares, in the order recipes and docs list them.
# A stage declared the newer way owns its section instead (`Stage.settings`, e.g. the fit stage's
# FitConfig in vtfset/fit/config.py); vtfset/stages/__init__.py adds those after these.
SECTIONS: tuple[tuple[str, type], ...] = (
    ("runner", RunnerConfig), ("probe", ProbeConfig), ("media", MediaConfig), ("track", TrackConfig),
    ("crop", CropConfig), ("mesh", MeshConfig), ("sync", SyncConfig), ("encode", EncodeConfig),
    ("smooth", SmoothConfig), ("agree", AgreeConfig), ("render", RenderConfig), ("identity", IdentityConfig),
    ("split", SplitConfig), ("shard", ShardConfig), ("stats", StatsConfig),
)


def assemble(owned: tuple[tuple[str, type], ...]) -> type:
    """The recipe's config class: its top-level keys, then SECTIONS, then the stage-owned sections.

    Its instances are frozen dataclasses like every section; it is `vtfset.config.PipelineConfig`
    (built once, on first use, from the stage registry)."""
    taken = {name for name, _ in SECTIONS}
    for name, cls in owned:
        if name in taken or not dataclasses.is_dataclass(cls):
            raise TypeError(f"stage-owned config section {name!r}: the name is taken or {cls!r} is no dataclass")
        taken.add(name)
    top = [
        ("name", str, setting("custom", "recipe name, recorded in provenance")),
        ("description", str, setting("", "what this recipe is for")),
        ("stages", list, setting([], "the stages this recipe runs, in order (empty: every stage of the registry); "
                                     "checked before any work: unknown names, an `after` the list lacks or lists "
                                     "later are refused", names=True)),
    ]
    sections = [(name, cls, field(default_factory=cls)) for name, cls in SECTIONS + tuple(owned)]
    cls = dataclasses.make_dataclass("PipelineConfig", top + sections, frozen=True,
                                     namespace={"to_dict": lambda self: dataclasses.asdict(self),
                                                "__doc__": "Every setting of one recipe."})
    cls.__module__ = __name__  # so that pickle finds it as vtfset.config.PipelineConfig
    return cls


def __getattr__(name: str) -> Any:
    if name == "PipelineConfig":  # assembled from the stage registry (PEP 562: built on first use)
        from .stages import PipelineConfig

        return PipelineConfig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(value: Any, tp: Any, f: dataclasses.Field, where: str) -> Any:
    """Coerce (int -> float only) and validate one scalar or list value against its field."""
    expected = _type_name(tp)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp in (int, float):
        ok = isinstance(value, tp) and not isinstance(value, bool)
    elif tp is list and f.metadata.get("names"):
        ok = isinstance(value, list) and all(isinstance(v, str) for v in value)
        expected = "a list of names (strings)"
    elif tp is list and f.metadata.get("choices"):
        ok = isinstance(value, list) and all(v in f.metadata["choices"] for v in value)
        expected = f"a list of {', '.join(map(repr, f.metadata['choices']))}"
    elif tp is list:
        ok = isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        expected = "a list of numbers"
    else:
        ok = isinstance(value, tp)
    if not ok:
        raise ConfigError(f"{where}: got {value!r} ({type(value).__name__}), expected {expected}")
    numbers = value if tp is list and not (f.metadata.get("choices") or f.metadata.get("names")) else [value] if tp is float else []
    if any(not math.isfinite(v) for v in numbers):
        raise ConfigError(f"{where}: got {value!r}, expected finite numbers (no nan or inf)")
    lo, hi, choices = f.metadata.get("min"), f.metadata.get("max"), f.metadata.get("choices")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{where}: got {value!r}, expected a value in [{lo}, {hi}]")
    if choices is not None and tp is not list and value not in choices:
        raise ConfigError(f"{where}: got {value!r}, expected one of {', '.join(map(repr, choices))}")
    return value


def _build(cls: type, table: dict, where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"{where}{unknown[0]}: unknown key, expected one of {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in table.items():
        tp, key = hints[name], f"{where}{name}"
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: got {value!r}, expected a table of {name} settings")
            kwargs[name] = _build(tp, value, f"{key}.")
        else:
            kwargs[name] = _check_value(value, tp, fields[name], key)
    obj = cls(**kwargs)
    check = getattr(obj, "_check", None)
    if check is not None:
        check(where)
    return obj


def parse_config(table: dict, source: str = "<config>") -> PipelineConfig:
    from .stages import PipelineConfig

    return _build(PipelineConfig, table, f"{source}: ")


def load_config(path: str | Path) -> PipelineConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the recipe ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text recipe (byte {e.start} is not UTF-8); expected a TOML file") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return _resolve_paths(parse_config(table, str(path)), path.resolve().parent)


def _resolve_paths(obj: Any, base: Path) -> Any:
    """Relative path keys made absolute against the recipe's folder, so a recipe means the same
    files from whatever directory it is run."""
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            changes[f.name] = _resolve_paths(value, base)
        elif f.metadata.get("path_unless") is not None and value not in f.metadata["path_unless"]:
            target = Path(value).expanduser()
            changes[f.name] = str(target if target.is_absolute() else (base / target).resolve())
    return dataclasses.replace(obj, **changes)


def describe(cls: type | None = None, prefix: str = "") -> list[tuple[str, Any, dict]]:
    """(dotted key, default, field metadata) for every key (of the whole recipe by default)."""
    if cls is None:
        from .stages import PipelineConfig as cls
    rows = []
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            rows += describe(type(value), f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", value, f.metadata))
    return rows


def markdown_reference() -> str:
    """The key table of docs/configuration.md (a test keeps the two identical)."""
    lines = ["| key | default | allowed | what it does |", "|---|---|---|---|"]
    for key, default, meta in describe():
        if meta.get("min") is not None:
            allowed = f"{meta['min']} .. {meta['max']}"
        elif meta.get("choices"):
            allowed = "one of " + ", ".join(map(repr, meta["choices"]))
        else:
            allowed = ""
        speed = " (speed only: changing it reruns nothing)" if meta.get("speed") else ""
        lines.append(f"| `{key}` | `{default!r}` | {allowed} | {meta.get('help', '')}{speed} |")
    return "\n".join(lines)

