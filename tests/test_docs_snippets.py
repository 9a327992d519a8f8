"""Every fenced Python snippet in docs/ runs as written.

Each snippet has a setup here that gives it what its page says it has (a head model, a corpus
folder, shards, an audio file); the snippet's own text is executed unchanged except for the
placeholder paths it names. A snippet added to the docs without a setup fails the first test.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

DOCS = Path(__file__).parent.parent / "docs"
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def snippets() -> dict[tuple[str, int], str]:
    return {(page.name, i): text for page in sorted(DOCS.glob("*.md"))
            for i, text in enumerate(FENCE.findall(page.read_text(encoding="utf-8")))}


def _head_arrays(n: int = 2):
    from vtfset.heads.layout import N_EXPRESSION, N_POSE, N_SHAPE

    rng = np.random.default_rng(0)
    pose = np.zeros((n, N_POSE))
    pose[:, 3] = 0.2  # the jaw a little open
    return rng.normal(0, 0.5, (n, N_SHAPE)), rng.normal(0, 0.5, (n, N_EXPRESSION)), pose


def stage_api(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    from vtfset.runner import Budget, ConfigView, File, Item, PerClip, Resources, Stage
    from vtfset.smoothing import SmoothConfig
    from vtfset.stages.smooth import SmoothResult

    def check(ns: dict) -> None:
        assert ns["STAGE"].name == "smooth" and ns["STAGE"].outputs["coefficients"].name == "smoothed.npz"
        from vtfset.stages import smooth

        # The page shows the smooth stage as it is declared: what it reads and its own section.
        assert (ns["STAGE"].after, ns["STAGE"].sections) == (smooth.STAGE.after, smooth.STAGE.sections) == (
            ("fit",), ("smooth",))

    return {"Path": Path, "Item": Item, "ConfigView": ConfigView, "Budget": Budget, "File": File,
            "PerClip": PerClip, "Resources": Resources, "Stage": Stage, "SmoothConfig": SmoothConfig,
            "SmoothResult": SmoothResult}, {}, check


def new_stage_module(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    def check(ns: dict) -> None:
        out = tmp / "out"
        out.mkdir()
        clips = {"c1": SimpleNamespace(result={"frames": 30}), "c2": SimpleNamespace(result={"frames": 12})}
        assert ns["run"](SimpleNamespace(id="s1"), {"smooth": clips}, None, out, None) == {"clips": 2, "frames": 42}
        assert json.loads((out / "summary.json").read_text()) == {"subject": "s1", "frames": 42}
        assert ns["STAGE"].after == ("smooth",)

    # The page shows a module inside vtfset/stages/, which imports the runner relatively.
    return {"__name__": "vtfset.stages.subject_stats", "__package__": "vtfset.stages"}, {}, check


def head_interface(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    import torch

    from vtfset.heads.standin import load_standin

    shape, exp, pose = _head_arrays()
    ns = {"model": load_standin().head, "shape": shape, "exp": exp, "pose": pose,
          "shape_t": torch.tensor(shape), "exp_t": torch.tensor(exp), "pose_t": torch.tensor(pose),
          "cam": np.array([[8.0, 0.0, 0.0]] * len(shape))}

    def check(ns: dict) -> None:
        assert ns["vertices"].shape == (2, ns["model"].n_vertices, 3)
        assert ns["pixels"].shape == (2, ns["model"].n_vertices, 2)
        assert 100 < float(np.median(ns["pixels"])) < 412  # the head is in the crop

    return ns, {}, check


def flame_loading(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    from test_flame_loader import flame_arrays, write_flame, write_landmark_embedding

    rng = np.random.default_rng(0)
    write_flame(tmp / "generic_model.pkl", flame_arrays(rng))
    write_landmark_embedding(tmp / "landmark_embedding.npy", rng)

    def check(ns: dict) -> None:
        assert ns["model"].landmarks68 is not None and ns["model"].landmarks5 is not None

    return {}, {"/path/to/generic_model.pkl": str(tmp / "generic_model.pkl"),
                "/path/to/landmark_embedding.npy": str(tmp / "landmark_embedding.npy")}, check


def rendering(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    from vtfset.heads.standin import load_standin

    standin = load_standin()
    shape, exp, pose = _head_arrays(1)
    vertices = standin.head.vertices(shape, exp, pose)[0]
    albedo = standin.albedo.colours(np.zeros((1, standin.albedo.basis.shape[-1]), np.float32))[0]
    light = np.zeros((9, 3))
    light[0] = 2.5  # ambient only
    crop_to_frame = np.array([[1.2, 0, 300], [0, 1.2, 40], [0, 0, 1]])  # a 512 crop inside 1280 x 720
    ns = {"model": standin.head, "vertices": vertices, "albedo": albedo, "light": light,
          "cam": np.array([8.0, 0.0, 0.0]), "crop_to_frame": crop_to_frame, "points": vertices[:10]}

    def check(ns: dict) -> None:
        assert ns["rendering"].rgb.shape == (224, 224, 3) and ns["rendering"].mask.mean() > 0.1
        from vtfset.heads.render import crop_view

        in_crop = crop_view(ns["cam"], 512).project(ns["points"])
        expected = in_crop @ ns["crop_to_frame"][:2, :2].T + ns["crop_to_frame"][:2, 2]
        assert np.allclose(ns["view"].project(ns["points"]), expected)

    return ns, {}, check


def truth_reading(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    from vtfset.synth.corpus import CorpusConfig, write_corpus

    write_corpus(tmp / "corpus", CorpusConfig(subjects=1, utterances=1, seconds=(1.0, 1.0)))

    def check(ns: dict) -> None:
        width, height = ns["meta"]["frame_size"]
        assert ((ns["pixels"] > 0) & (ns["pixels"] < [width, height])).mean() > 0.99

    return {}, {"DIR/": str(tmp / "corpus") + "/"}, check


def trainer_api(tmp: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[dict, dict, callable]:
    import av

    from vtfset.trainer import config as trainer_config
    from vtfset.trainer.synthetic import SyntheticConfig, synthetic_samples, write_sample_shards

    samples = synthetic_samples(SyntheticConfig(subjects=3, utterances=2, seconds=(2.0, 2.5), test_subjects=1,
                                                val_subjects=0))
    write_sample_shards(samples, tmp / "shards")
    with av.open(str(tmp / "speech.mp3"), "w") as out:  # an mp3, as the page says any format PyAV reads
        from vtfset.media.audio import mux_audio

        rate = 22050
        t = np.arange(rate * 2) / rate
        mux_audio(out, out.add_stream("libmp3lame", rate=rate, layout="mono"),
                  (0.3 * np.sin(2 * np.pi * 180 * t) * (np.sin(2 * np.pi * 3 * t) > 0)).astype(np.float32))
    tiny = trainer_config.preset("tiny")
    short = dataclasses.replace(tiny, vqvae_optim=dataclasses.replace(tiny.vqvae_optim, epochs=1),
                                transformer_optim=dataclasses.replace(tiny.transformer_optim, epochs=1))
    # The snippet trains the tiny preset as it is; here for one epoch of each part, to keep it short.
    monkeypatch.setattr(trainer_config, "load_config", lambda name: short if name == "tiny" else tiny)
    monkeypatch.chdir(tmp)

    def check(ns: dict) -> None:
        assert (tmp / "runs" / "tiny" / "model.pt").is_file()
        with av.open(str(tmp / "speech.mp4")) as video:
            assert video.streams.video and video.streams.audio

    return {}, {}, check


SETUPS = {
    ("architecture.md", 0): stage_api,
    ("architecture.md", 1): new_stage_module,
    ("models.md", 0): head_interface,
    ("models.md", 1): flame_loading,
    ("models.md", 2): rendering,
    ("synth.md", 0): truth_reading,
    ("trainer.md", 0): trainer_api,
}


def test_every_python_snippet_in_the_docs_has_a_setup_here():
    assert set(snippets()) == set(SETUPS)


@pytest.mark.slow
@pytest.mark.parametrize("where", sorted(SETUPS), ids=lambda w: f"{w[0]}#{w[1]}")
def test_the_snippet_runs_as_written(where, tmp_path, monkeypatch):
    ns, paths, check = SETUPS[where](tmp_path, monkeypatch)
    code = snippets()[where]
    for placeholder, real in paths.items():
        assert placeholder in code, f"{where}: the snippet no longer names {placeholder}"
        code = code.replace(placeholder, real)
    exec(compile(code, f"docs/{where[0]} snippet {where[1]}", "exec"), ns)
    check(ns)
