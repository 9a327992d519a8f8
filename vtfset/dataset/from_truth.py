"""Shards of a `vtfset synth` corpus's ground truth, in the same format as the pipeline's.

One sample per video, `coefficients` = "truth": the per-frame arrays are the parameters the
videos were rendered from, the audio is the video's own track (AAC, decoded with PyAV and
resampled to 16 kHz mono on the frames' time grid). A trainer measured on these shards is
measured apart from the encoder: whatever it fails to learn is not the encoder's error.

For a truth sample the "crop" is the square the corpus's camera is relative to (truth `box`),
scaled to 512 pixels: `crop_transform` maps source pixels into it, `landmarks` are the truth's
five points in it, and `cam` (DECA's camera relative to that square) projects into it exactly as
a DECA camera projects into its crop. There are no raw arrays and no mp4.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

import av
import numpy as np

from vtfset.manifest import clip_id, load_manifest
from vtfset.media.audio import read_span, sample_range
from vtfset.synth.truth import load_truth

from .config import SampleConfig, ShardConfig
from .format import build_sample, check_key
from .schema import COEFFICIENTS, SAMPLE_RATE
from .shards import ShardInfo, write_index, write_split
from .split import SubjectInfo, assign_splits, split_sizes

CROP_SIZE = 512


def box_transforms(box: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """N x 3 x 3 from source pixels to the crop: each truth box (x0, y0, side) scaled to `size`.

    Truth boxes are in continuous pixel coordinates (0 at the frame's left edge); the transform maps
    pixel-centre coordinates (pixel i's centre at i), as the crop stage's and OpenCV's do."""
    box = np.asarray(box, dtype=np.float64)
    s = size / box[:, 2]
    m = np.zeros((len(box), 3, 3))
    m[:, 0, 0] = m[:, 1, 1] = s
    m[:, 0, 2] = s * (0.5 - box[:, 0]) - 0.5
    m[:, 1, 2] = s * (0.5 - box[:, 1]) - 0.5
    m[:, 2, 2] = 1
    return m


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.einsum("nij,npj->npi", m[:, :2, :2], points) + m[:, None, :2, 2]


def first_frame_time(path: Path) -> float:
    """The presentation time of a video's first frame: the origin of its frame and sample grid."""
    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            return float(frame.time or 0.0)
    raise ValueError(f"{path}: no video frames")


def write_truth_shards(corpus_dir: str | Path, out_root: str | Path, ratios: dict[str, float] | None = None,
                       seed: int = 0, balance: str = "hours", shard_config: ShardConfig = ShardConfig(),
                       sample_config: SampleConfig = SampleConfig(),
                       videos: Iterable[str] | None = None) -> list[ShardInfo]:
    """Shards of the corpus's truth into out_root (`<split>/<split>-NNNNNN.tar` + index.json).

    ratios: {split: share}, default 0.8 / 0.1 / 0.1; splits are subject-disjoint (vtfset.dataset.split),
    honouring the manifest's `split` column. videos: only these video ids (default: all).
    """
    corpus_dir, out_root = Path(corpus_dir), Path(out_root)
    ratios = dict(ratios) if ratios is not None else {"train": 0.8, "val": 0.1, "test": 0.1}
    rows = {row.video_id: row for row in load_manifest(corpus_dir / "manifest.csv")}
    wanted = sorted(rows if videos is None else videos)
    truths: dict[str, tuple[dict[str, np.ndarray], dict, str]] = {}
    for video in wanted:
        path = corpus_dir / "truth" / f"{video}.npz"
        if video not in rows:
            raise KeyError(f"{corpus_dir / 'manifest.csv'}: no video {video!r}")
        arrays, meta = load_truth(path)
        truths[video] = arrays, meta, hashlib.sha256(path.read_bytes()).hexdigest()

    subjects: dict[str, SubjectInfo] = {}
    for video, (arrays, meta, _) in truths.items():
        row = rows[video]
        seconds = meta["frames"] / meta["fps"]
        info = subjects.get(row.subject_id)
        if info is not None and info.forced_split != row.split and row.split is not None:
            raise ValueError(f"{corpus_dir / 'manifest.csv'}: subject {row.subject_id!r} pinned to both "
                             f"{info.forced_split!r} and {row.split!r}")
        subjects[row.subject_id] = SubjectInfo(clips=(info.clips if info else 0) + 1,
                                               seconds=(info.seconds if info else 0.0) + seconds,
                                               forced_split=row.split or (info.forced_split if info else None))
    assignment = assign_splits(subjects, ratios, seed, balance)

    keys = {check_key(clip_id(video, 0)): video for video in truths}  # the whole video is one clip
    shards: list[ShardInfo] = []
    for split in ratios:
        split_keys = [k for k, video in keys.items() if assignment[rows[video].subject_id] == split]
        if not split_keys:
            continue
        shards += write_split(out_root, split, split_keys,
                              lambda key: _sample(corpus_dir, rows[keys[key]], key, split, *truths[keys[key]],
                                                  sample_config), shard_config)
    sizes = split_sizes(subjects, assignment)
    fingerprint = hashlib.sha256("".join(sorted(digest for *_, digest in truths.values())).encode()
                                 + repr((sorted(ratios.items()), seed, balance)).encode()).hexdigest()
    write_index(out_root, shards, {"source": "truth", "split_sizes": sizes},
                fingerprint)
    return shards


def _sample(corpus_dir: Path, row, key: str, split: str, arrays: dict[str, np.ndarray], meta: dict,
            digest: str, config: SampleConfig) -> dict[str, bytes]:
    video_path = Path(row.path) if Path(row.path).is_absolute() else corpus_dir / row.path
    # As the manifest gives it (relative to the corpus), so the bytes do not depend on where the corpus lies.
    try:
        source = video_path.resolve().relative_to(corpus_dir.resolve()).as_posix()
    except ValueError:
        source = str(row.path)
    n, fps = int(meta["frames"]), float(meta["fps"])
    g0, g1 = sample_range(0, n, fps, SAMPLE_RATE)
    audio, _padded = read_span(video_path, first_frame_time(video_path), g0, g1, SAMPLE_RATE)
    transform = box_transforms(arrays["box"])
    # Truth landmarks are continuous coordinates; the transform takes pixel-centre ones.
    landmarks = _apply(transform, arrays["landmarks5"].astype(np.float64) - 0.5)
    sample_meta = {
        "key": key, "video_id": row.video_id, "clip_id": key, "subject": row.subject_id, "split": split,
        "fps": fps, "sample_rate": SAMPLE_RATE, "start_s": 0.0, "end_s": n / fps, "source": source,
        "pack": {"name": "truth", "head": meta.get("head")},
        "fingerprints": {"truth": digest}, "qa": {"verdict": "unreviewed", "flags": []},
        "coefficients": "truth", "synthetic": True, "license": row.license,
    }
    sample_arrays = {**{name: arrays[name] for name in COEFFICIENTS}, "identity_shape": arrays["shape"][0],
                     "identity_tex": arrays["tex"][0], "crop_transform": transform, "landmarks": landmarks}
    return build_sample(sample_meta, (audio, SAMPLE_RATE), sample_arrays, None, config)
