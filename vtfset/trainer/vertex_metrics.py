"""Metrics in vertex space, the field's units: the motion posed on the head mesh and compared
there, as FaceFormer, CodeTalker, SelfTalk and DiffPoseTalk report them.

For each clip, the predicted and the real motion are posed on the same head (the neutral identity,
shape 0, and no head rotation: the lips are judged apart from where the head points), giving
vertex sequences P and R (frames x vertices x 3, millimetres):

- LVE, lip vertex error (FaceFormer): per frame the largest distance over the lip vertices,
      LVE = mean_t max_{v in lips} ||P_tv - R_tv||,
  averaged over all frames of all clips.
- FDD, upper-face dynamics deviation (CodeTalker): a vertex's dynamics is the standard deviation
  over time of its displacement from the neutral template T,
      dyn(M)_v = std_t ||M_tv - T_v||,
      FDD = mean_{v in upper face} |dyn(P)_v - dyn(R)_v|,
  per clip, averaged over clips. It asks whether the brows and eyes move as much as the real ones.
- MOD, mouth opening difference (SelfTalk's mouth-opening measure, taken as an error): the
  opening is the distance between the upper and the lower inner lip,
      MOD = mean_t |open(P_t) - open(R_t)|.
- BA, beat alignment (Bailando's, as DiffPoseTalk applies it to head pose): the head's kinematic
  beats B_h are the local minima of its angular speed (where a nod or turn ends), the audio's beats
  B_a the peaks of its onset strength (spectral flux of the log-mel frames); each head beat scores
  how near the nearest audio beat is,
      BA = mean_{t in B_h} exp(-min_{s in B_a} (t - s)^2 / (2 sigma^2)),   sigma = 3 frames.
  Higher is better; the real motion's BA is the reference.

Regions (vtfset/heads/regions.py): the stand-in head defines its own; a FLAME head takes them from
FLAME's region masks. Without the masks, these metrics are reported as unavailable, never guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from vtfset.heads.layout import GLOBAL_ROTATION, JAW_ROTATION, N_POSE, N_SHAPE, Joint
from vtfset.heads.model import HeadModel
from vtfset.heads.regions import FaceRegions
from vtfset.trainer.data import GROUPS

MM = 1000.0  # the heads are in metres
BEAT_SIGMA_FRAMES = 3.0
VERTEX_CHUNK = 256  # frames posed at once


def lengths(xyz: np.ndarray) -> np.ndarray:
    """|| . || over the last axis of 3, as np.linalg.norm(axis=-1) computes it to the bit (the
    squares summed in the same order), several times faster: the metrics take millions."""
    return np.sqrt(xyz[..., 0] ** 2 + xyz[..., 1] ** 2 + xyz[..., 2] ** 2)


def lip_vertex_error(predicted: np.ndarray, real: np.ndarray, lips: np.ndarray) -> np.ndarray:
    """Per frame: the largest distance over the lip vertices (frames)."""
    return lengths(predicted[:, lips] - real[:, lips]).max(axis=1)


def dynamics(vertices: np.ndarray, template: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Per region vertex: the standard deviation over time of its distance from the template."""
    return lengths(vertices[:, region] - template[region]).std(axis=0)


def upper_face_dynamics_deviation(predicted: np.ndarray, real: np.ndarray, template: np.ndarray,
                                  upper_face: np.ndarray, real_dynamics: np.ndarray | None = None) -> float:
    """`real_dynamics`: dynamics(real, ...), when already known."""
    if real_dynamics is None:
        real_dynamics = dynamics(real, template, upper_face)
    return float(np.abs(dynamics(predicted, template, upper_face) - real_dynamics).mean())


def mouth_opening(vertices: np.ndarray, regions: FaceRegions) -> np.ndarray:
    return lengths(vertices[:, regions.upper_lip].mean(1) - vertices[:, regions.lower_lip].mean(1))


def local_minima(x: np.ndarray) -> np.ndarray:
    """Frames where x is below both neighbours (the ends excluded)."""
    if len(x) < 3:
        return np.zeros(0, dtype=int)
    return np.flatnonzero((x[1:-1] < x[:-2]) & (x[1:-1] <= x[2:])) + 1


def head_beats(pose: np.ndarray) -> np.ndarray:
    """The head's kinematic beats: local minima of its angular speed (global rotation, rad/frame)."""
    speed = np.linalg.norm(np.diff(np.asarray(pose, dtype=np.float64)[:, GLOBAL_ROTATION], axis=0), axis=1)
    return local_minima(speed) + 1  # speed[k] is between frames k and k + 1


def audio_beats(mel: np.ndarray) -> np.ndarray:
    """The audio's beats: peaks of its onset strength (the log-mel frames' positive spectral flux)
    above the clip's mean strength."""
    flux = np.concatenate([[0.0], np.maximum(np.diff(np.asarray(mel, dtype=np.float64), axis=0), 0).sum(1)])
    peaks = local_minima(-flux)
    return peaks[flux[peaks] > flux.mean()]


def beat_alignment(motion_beats: np.ndarray, music_beats: np.ndarray, sigma: float = BEAT_SIGMA_FRAMES) -> float | None:
    """Bailando's BA of one clip; None when it has no head beat or no audio beat to compare."""
    if len(motion_beats) == 0 or len(music_beats) == 0:
        return None
    nearest = np.abs(np.asarray(motion_beats, float)[:, None] - np.asarray(music_beats, float)[None]).min(1)
    return float(np.mean(np.exp(-nearest ** 2 / (2 * sigma ** 2))))


@dataclass(frozen=True)
class Reference:
    """A real clip as every row is compared with it: its regions' vertices (frames x U x 3, mm),
    their upper-face dynamics, its mouth opening per frame and its audio beats."""
    vertices: np.ndarray
    dynamics: np.ndarray
    opening: np.ndarray
    audio_beats: np.ndarray


class VertexMetrics:
    """LVE, FDD and MOD (millimetres) and BA of predicted against real motion on one head."""

    def __init__(self, head: HeadModel, regions: FaceRegions):
        self.head, self.regions = head, regions
        # Only the regions' vertices are posed (a few hundred of the mesh's thousands): `pose`
        # returns those, and `posed_regions` indexes them.
        used = np.unique(np.concatenate([regions.lips, regions.upper_face, regions.upper_lip, regions.lower_lip]))
        # The vertices the jaw moves first: the poser then reads and weights them as one slice.
        used = used[np.argsort(np.asarray(head.skinning_weights)[used, Joint.JAW] == 0, kind="stable")]
        local = {int(v): i for i, v in enumerate(used.tolist())}
        self.posed_regions = FaceRegions(*(np.array([local[int(v)] for v in getattr(regions, f.name)], dtype=np.int64)
                                           for f in fields(FaceRegions)))
        self._pose_subset = head.subset_poser(used)
        self._template = head.template[used] * MM

    def pose(self, motion: np.ndarray) -> np.ndarray:
        """Motion (frames x 184: global 3, jaw 3, exp 50, ...) on the neutral head, no head
        rotation: frames x U x 3 in millimetres, the regions' U vertices (see `posed_regions`)."""
        n = len(motion)
        if n > 1 and np.array_equal(motion[1:], np.broadcast_to(motion[0], motion[1:].shape)):
            return np.broadcast_to(self.pose(motion[:1]), (n, len(self._template), 3))  # one pose, e.g. mean motion
        exp = np.asarray(motion[:, GROUPS["exp"]], dtype=np.float64)
        pose = np.zeros((n, N_POSE))
        pose[:, JAW_ROTATION] = motion[:, GROUPS["jaw"]]
        out = np.empty((n, len(self._template), 3))
        for a in range(0, n, VERTEX_CHUNK):
            b = min(n, a + VERTEX_CHUNK)
            out[a:b] = self._pose_subset(np.zeros((b - a, N_SHAPE)), exp[a:b], pose[a:b])
        return np.multiply(out, MM, out=out)

    def references(self, real: list[np.ndarray], mels: list[np.ndarray]) -> list[Reference]:
        """What every row is compared with, once per real clip."""
        out = []
        for r, mel in zip(real, mels):
            vertices = self.pose(r)
            out.append(Reference(vertices, dynamics(vertices, self._template, self.posed_regions.upper_face),
                                 mouth_opening(vertices, self.posed_regions), audio_beats(mel)))
        return out

    def __call__(self, predicted: list[np.ndarray], real: list[np.ndarray], mels: list[np.ndarray],
                 references: list[Reference] | None = None) -> dict:
        """`references`: `references(real, mels)`, when several rows are compared with the same clips."""
        lve, mod, fdd, ba = [], [], [], []
        regions, template = self.posed_regions, self._template
        references = references or self.references(real, mels)
        for i, (p, r, ref) in enumerate(zip(predicted, real, references)):
            n = min(len(p), len(r))
            pv = self.pose(p[:n])
            lve.append(lip_vertex_error(pv, ref.vertices[:n], regions.lips))
            mod.append(np.abs(mouth_opening(pv, regions) - ref.opening[:n]))
            whole = n == len(r)  # else the reference's figures of the whole clip are taken again over n frames
            fdd.append(upper_face_dynamics_deviation(pv, ref.vertices[:n], template, regions.upper_face,
                                                     ref.dynamics if whole else None))
            score = beat_alignment(head_beats(p[:n]), ref.audio_beats if whole else audio_beats(mels[i][:n]))
            if score is not None:
                ba.append(score)
        return {"lve_mm": float(np.mean(np.concatenate(lve))), "fdd_mm": float(np.mean(fdd)),
                "mod_mm": float(np.mean(np.concatenate(mod))), "ba": float(np.mean(ba)) if ba else None}

    def real_beat_alignment(self, real: list[np.ndarray], mels: list[np.ndarray]) -> float | None:
        scores = [s for r, mel in zip(real, mels) if (s := beat_alignment(head_beats(r), audio_beats(mel))) is not None]
        return float(np.mean(scores)) if scores else None
