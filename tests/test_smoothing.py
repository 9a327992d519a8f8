"""The paper's weighted window: rotations averaged as rotations, no window across a clip's edge,
causal by default, zero-lag when centred, identity as a per-clip constant."""

import os
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline_fixtures import RECIPE
from vtfset.cli import main
from vtfset.smoothing import SmoothConfig, clip_identity, jitter, lag_frames, smooth, smooth_rotations, smooth_vectors, window
from vtfset.recipe import finished, output_path
from vtfset.workspace import Workspace

PAPER = window([-3, -2, -1, 0], [0.1, 0.2, 0.3, 0.4], centred=False)


def reference_means(rotvecs, offsets, weights):
    """scipy's weighted rotation mean over each clipped window, frame by frame."""
    out = []
    for t in range(len(rotvecs)):
        idx = [(t + o, w) for o, w in zip(offsets, weights) if 0 <= t + o < len(rotvecs)]
        r = Rotation.from_rotvec(rotvecs[[i for i, _ in idx]])
        out.append(r.mean(weights=[w for _, w in idx]))
    return out


def geodesic_deg(a: Rotation, b: Rotation) -> float:
    return float(np.rad2deg((a.inv() * b).magnitude()))


@pytest.mark.parametrize("degrees", [
    [178, 179, -179, -178, 180, 179, -177],  # about z, across the axis-angle wrap at 180
    [175, 179.5, 179.9, 179.0, 176, 178, 179.7],  # near 180 without crossing
    [-5, 3, 10, -8, 2, 0, 7],  # small rotations
])
def test_rotations_are_averaged_as_rotations(degrees):
    rng = np.random.default_rng(0)
    axis = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    rotvecs = np.deg2rad(np.asarray(degrees, float))[:, None] * axis + rng.normal(0, 0.01, (len(degrees), 3))
    ours = smooth_rotations(rotvecs, *PAPER)
    for t, ref in enumerate(reference_means(rotvecs, *PAPER)):
        assert geodesic_deg(Rotation.from_rotvec(ours[t]), ref) < 1e-6


def test_averaging_axis_angle_numbers_would_be_wrong_across_the_wrap():
    rotvecs = np.deg2rad([[0, 0, 179.0], [0, 0, -179.0]])
    ours = Rotation.from_rotvec(smooth_rotations(rotvecs, np.array([-1, 0]), np.array([0.5, 0.5]))[1])
    naive = Rotation.from_rotvec(rotvecs.mean(axis=0))
    assert geodesic_deg(ours, Rotation.from_rotvec([0, 0, np.pi])) < 1e-6
    assert geodesic_deg(naive, Rotation.from_rotvec([0, 0, np.pi])) > 170


def test_the_smoothed_rotation_keeps_the_raw_branch():
    rotvecs = np.deg2rad([[0, 0, 179.0], [0, 0, -179.5], [0, 0, -179.0]])
    ours = smooth_rotations(rotvecs, *PAPER)
    # Each smoothed value is spelled near its raw value (never 360 degrees away from it).
    assert np.abs(ours - rotvecs).max() < np.deg2rad(2)


def test_windows_stop_at_the_clip_edge_and_renormalise():
    x = np.arange(6, dtype=np.float64)[:, None] ** 2
    y = smooth_vectors(x, *PAPER)
    assert y[0, 0] == x[0, 0]
    assert y[1, 0] == pytest.approx((0.3 * x[0, 0] + 0.4 * x[1, 0]) / 0.7)
    assert y[5, 0] == pytest.approx(0.1 * x[2, 0] + 0.2 * x[3, 0] + 0.3 * x[4, 0] + 0.4 * x[5, 0])


def test_paper_window_is_causal_with_one_frame_of_lag():
    x = np.random.default_rng(1).normal(size=(20, 3))
    y = smooth_vectors(x, *PAPER)
    x2 = x.copy()
    x2[11:] += 5.0  # the future changes; frames up to 10 must not
    assert np.array_equal(smooth_vectors(x2, *PAPER)[:11], y[:11])
    assert lag_frames(*PAPER) == pytest.approx(1.0)


def test_centred_window_has_zero_lag():
    offsets, weights = window([-3, -2, -1, 0], [0.1, 0.2, 0.3, 0.4], centred=True)
    assert sorted(offsets.tolist()) == [-3, -2, -1, 0, 1, 2, 3]
    assert lag_frames(offsets, weights) == pytest.approx(0.0)
    ramp = np.arange(30, dtype=np.float64)[:, None]
    assert np.allclose(smooth_vectors(ramp, offsets, weights)[3:-3], ramp[3:-3])


def make_clip(n=60, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2, n)
    pose = np.stack([0.2 * np.sin(t), 0.1 * np.cos(t), 0 * t, 0.1 + 0.1 * np.sin(3 * t), 0 * t, 0 * t], 1)
    return {
        "shape": rng.normal(0, 1, (1, 100)) + rng.normal(0, 0.05, (n, 100)),
        "tex": rng.normal(0, 1, (1, 50)) + rng.normal(0, 0.05, (n, 50)),
        "exp": np.sin(t)[:, None] * np.ones((1, 50)) + rng.normal(0, 0.05, (n, 50)),
        "pose": pose + rng.normal(0, 0.01, (n, 6)),
        "cam": np.ones((n, 3)) + rng.normal(0, 0.01, (n, 3)),
        "light": np.ones((n, 27)) + rng.normal(0, 0.01, (n, 27)),
        "detail": rng.normal(0, 0.1, (n, 128)),
    }


def test_smoothing_reduces_jitter_in_every_group():
    clip = {k: v.astype(np.float32) for k, v in make_clip().items()}
    smoothed, figures = smooth(clip, SmoothConfig(weights_jaw=[]))  # the linear weights for every group
    for group, f in figures.items():
        assert f["ratio"] < 0.7, group
    assert jitter(smoothed["exp"]) == pytest.approx(figures["exp"]["jitter_smoothed"])
    assert smoothed["pose"].dtype == np.float32


def test_groups_not_listed_are_left_raw():
    clip = make_clip()
    # The jaw gets the paper's window (not the recipe's pass-through), so smoothing it shows.
    smoothed, figures = smooth(clip, SmoothConfig(groups=["jaw"], weights_jaw=[0.1, 0.2, 0.3, 0.4]))
    assert np.array_equal(smoothed["exp"], clip["exp"]) and figures["exp"]["ratio"] == 1.0
    assert np.array_equal(smoothed["pose"][:, :3], clip["pose"][:, :3])
    assert np.abs(smoothed["pose"][:, 3:] - clip["pose"][:, 3:]).max() > 5e-3  # noise std 0.01 removed
    assert figures["jaw"]["ratio"] < 0.7


def measured_lag(raw: np.ndarray, smoothed: np.ndarray) -> float:
    """Frames by which `smoothed` trails `raw`: the shift of raw (linear interpolation, 0.01-frame
    steps) that matches it best, on the clip's interior."""
    t = np.arange(len(raw), dtype=np.float64)
    inner = slice(8, len(raw) - 8)
    shifts = np.arange(-3, 3, 0.01)
    errors = [np.square(np.interp(t - d, t, raw)[inner] - smoothed[inner]).mean() for d in shifts]
    return float(shifts[int(np.argmin(errors))])


def test_savgol_alternative_smooths_with_zero_lag_and_the_paper_window_lags_one_frame():
    n = 120
    t = np.arange(n)
    exp = (np.sin(2 * np.pi * t / 40)[:, None] * np.ones((1, 50))).astype(np.float64)
    clip = make_clip(n) | {"exp": exp}
    savgol, figures = smooth(clip, SmoothConfig(method="savgol"))
    paper, _ = smooth(clip, SmoothConfig())
    assert abs(measured_lag(exp[:, 0], savgol["exp"][:, 0])) < 0.05
    assert measured_lag(exp[:, 0], paper["exp"][:, 0]) == pytest.approx(1.0, abs=0.1)
    noisy = make_clip(n)
    _, figures = smooth(noisy, SmoothConfig(method="savgol"))
    assert all(f["ratio"] < 1 for f in figures.values())


def test_identity_is_the_clip_median_with_its_spread():
    clip = make_clip()
    values, spread = clip_identity(clip)
    assert np.allclose(values["shape"], np.median(clip["shape"], axis=0))
    assert 0.02 < spread["shape"] < 0.05  # noise std 0.05 -> MAD about 0.034


def test_each_group_can_have_its_own_weights():
    clip = make_clip()
    cfg = SmoothConfig(weights_exp=[0.0, 0.0, 0.0, 1.0])
    smoothed, figures = smooth(clip, cfg)
    assert np.array_equal(smoothed["exp"], clip["exp"])  # all weight on t: unchanged
    assert figures["exp"]["lag_frames"] == 0.0
    assert figures["global"]["lag_frames"] == pytest.approx(1.0)
    assert figures["jaw"]["lag_frames"] == 0.0  # the recipe leaves the jaw raw


@pytest.mark.slow
def test_smooth_runs_on_the_encoded_clips_and_reruns_alone(cropped, tmp_path):
    ws = Workspace(cropped / "work")
    clip = sorted(finished(ws.root, "smooth"))[0]
    record = ws.record("smooth", clip)["result"]
    assert record["lag_frames"] == 1.0 and set(record["jitter"]) == {"global", "jaw", "exp", "detail", "cam", "light"}
    with np.load(output_path(ws.root, "smooth", clip, "coefficients")) as z:
        assert z["pose"].shape == (record["frames"], 6) and np.ptp(z["shape"], axis=0).max() == 0

    work = tmp_path / "work"
    shutil.copytree(cropped / "work", work)
    recipe = tmp_path / "recipe.toml"
    recipe.write_text(RECIPE.format(pack=cropped / "pack-named") + "[smooth]\ncentred = true\n")
    assert main(["run", "--pipeline", str(recipe), "--manifest", str(cropped / "manifest.csv"), "--workdir", str(work), "--until", "smooth"]) == 0
    again = Workspace(work)
    rerun = {e["stage"] for e in again.events() if e["event"] == "start" and e["run"] == again.record("smooth", clip)["run"]}
    assert rerun == {"smooth"}
    assert abs(again.record("smooth", clip)["result"]["lag_frames"]) < 1e-9


def test_the_same_bytes_whatever_the_blas_thread_count():
    """Ray's workers run one BLAS thread, the local ones two: the smoothed bytes (and so the shards'
    checksums) must not depend on it. A matrix product did (about 1e-9 on some clip lengths)."""
    import subprocess
    import sys

    script = ("import hashlib, numpy as np\n"
              "from vtfset.smoothing import smooth_rotations, smooth_vectors, window\n"
              "rng = np.random.default_rng(0)\n"
              "o, w = window([-3, -2, -1, 0], [0.1, 0.2, 0.3, 0.4], False)\n"
              "h = hashlib.sha256()\n"
              "for n in (60, 90, 128, 333, 512):\n"
              "    for d in (3, 100, 184):\n"
              "        h.update(smooth_vectors(rng.normal(size=(n, d)).astype(np.float32), o, w).tobytes())\n"
              "    h.update(smooth_rotations(rng.normal(0, 0.3, (n, 3)).astype(np.float32), o, w).tobytes())\n"
              "print(h.hexdigest())\n")
    digests = set()
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
        digests.add(subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                                   check=True).stdout)
    assert len(digests) == 1
