"""The VividTalker trainer: features, VQ-VAE, the window transformer's mask, training, resume,
eval, animate, and its errors. Tiny sizes throughout (the whole file runs in well under a minute)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import av
import numpy as np
import pydantic
import pytest
import torch

from vtfset.trainer import checkpoint
from vtfset.trainer.animation import animate, read_audio
from vtfset.cli.train import add_commands
from vtfset.trainer.config import (FeatureConfig, OptimConfig, TransformerConfig, VQConfig, load_config, preset)
from vtfset.trainer.errors import TrainerError
from vtfset.trainer.eval import evaluate, format_report
from vtfset.trainer.features import group_windows, log_mel_frames, mel_filterbank
from vtfset.trainer.synthetic import SyntheticConfig, synthetic_samples
from vtfset.trainer.training import train
from vtfset.trainer.vqvae import MotionVQVAE, Quantizer
from vtfset.trainer.window import FrameTransformer, WindowTransformer, window_mask

pytestmark = pytest.mark.slow  # training runs, if tiny ones

W = 12


def tiny(ablation: str = "full", epochs: int = 2, **changes):
    base = preset("tiny", ablation)
    return dataclasses.replace(
        base, vqvae=VQConfig(d_model=16, layers=1, heads=2, codebook_size=32, code_dim=8),
        transformer=TransformerConfig(d_model=16, layers=1, heads=2, dropout=0.1),
        vqvae_optim=OptimConfig(epochs=epochs, batch_size=16, learning_rate=3e-3),
        transformer_optim=OptimConfig(epochs=epochs, batch_size=16, learning_rate=3e-3), **changes)


@pytest.fixture(scope="module")
def samples():
    return synthetic_samples(SyntheticConfig(subjects=4, utterances=2, seconds=(2.0, 2.5), test_subjects=1,
                                             val_subjects=0))


@pytest.fixture(scope="module")
def run(samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(samples, tiny(epochs=8), out, log=lambda line: None)
    return out


# ---- features ----

def test_log_mel_is_aligned_to_frame_times_not_a_rounded_hop():
    config = FeatureConfig()
    rate, fps = config.sample_rate, config.fps
    audio = np.zeros(rate * 20, np.float32)  # 20 s: a rounded hop (533) would drift by 0.6 frames here
    bursts = [15, 300, 590]
    for frame in bursts:
        centre = round(frame / fps * rate)
        t = np.arange(-160, 160)
        audio[centre + t] = 0.5 * np.sin(2 * np.pi * 1000 * t / rate) * np.hanning(320)
    mel = log_mel_frames(audio, 600, config)
    assert mel.shape == (600, 80) and mel.dtype == np.float32
    energy = mel.sum(1)
    for frame in bursts:
        assert int(np.argmax(energy[frame - 5:frame + 6])) == 5, frame
    # Past the end of the audio, frames read silence (the log floor).
    assert np.allclose(log_mel_frames(audio[:rate], 40, config)[35:], np.log(config.log_floor))


def test_log_mel_frames_interpolate_every_band_as_np_interp_does():
    """The frames are the STFT grid's log-mel interpolated at the frame times, all bands at once:
    the same values, bit for bit, as np.interp band by band (frames past the end read the floor)."""
    from vtfset.trainer.features import log_mel

    config = FeatureConfig()
    audio = np.random.default_rng(3).normal(0, 0.1, int(config.sample_rate * 1.37)).astype(np.float32)
    values, times = log_mel(audio, config)
    frames = 45  # the audio ends at frame 41
    expected = np.stack([np.interp(np.arange(frames) / config.fps, times, values[:, band],
                                   right=np.log(config.log_floor)) for band in range(config.n_mels)], 1)
    np.testing.assert_array_equal(log_mel_frames(audio, frames, config), expected.astype(np.float32))


def test_audio_envelope_is_the_rms_over_each_frames_span():
    """Per frame the RMS of the samples in [t - 0.5/fps, t + 0.5/fps), the spans cut by rounding;
    frames past the end of the audio read 0, and a frame whose span is cut short by the end uses
    what is left. Checked against the span-by-span mean of the squares (to the last bit or two)."""
    from vtfset.trainer.features import audio_envelope

    config = FeatureConfig()
    rng = np.random.default_rng(5)
    audio = (rng.normal(0, 0.1, 16000 + 250) * np.linspace(0, 2, 16250)).astype(np.float32)
    audio[4000:6000] = 0  # silence: its frames read exactly 0
    frames = 34  # the audio ends inside frame 30's span
    expected = np.zeros(frames)
    for i in range(frames):
        a = max(0, round((i / config.fps - 0.5 / config.fps) * config.sample_rate))
        b = min(len(audio), round((i / config.fps + 0.5 / config.fps) * config.sample_rate))
        if b > a:
            expected[i] = np.sqrt(np.mean(audio[a:b].astype(np.float64) ** 2))
    envelope = audio_envelope(audio, frames, config)
    np.testing.assert_allclose(envelope, expected, rtol=1e-15, atol=0)
    assert envelope[31:].tolist() == [0.0] * 3 and envelope[30] > 0
    assert envelope[8:10].tolist() == [0.0, 0.0]  # 0.267-0.333 s lies in the silence
    assert audio_envelope(np.zeros(0, np.float32), 4, config).tolist() == [0.0] * 4


def test_mel_filterbank_covers_the_band_with_unit_area_filters():
    config = FeatureConfig()
    bank = mel_filterbank(config).numpy()
    assert bank.shape == (80, config.n_fft // 2 + 1) and (bank >= 0).all()
    step = config.sample_rate / config.n_fft
    assert np.allclose(bank.sum(1)[10:] * step, 1.0, rtol=0.1)  # the narrow low filters fall between bins
    assert (bank.sum(0)[2:-10] > 0).all()


def test_group_windows_pads_the_last_window():
    x = np.arange(30, dtype=np.float32).reshape(30, 1)
    windows = group_windows(x, W)
    assert windows.shape == (3, W, 1) and windows[2, -1, 0] == 29.0
    assert group_windows(x, W, pad_value=-1.0)[2, -1, 0] == -1.0


def test_detail_identity_removal_keeps_the_detail_motion(samples):
    from vtfset.trainer.data import GROUPS, load_clips, without_detail_identity

    clips = load_clips(samples, "train", FeatureConfig())
    moved = without_detail_identity(clips)
    detail = GROUPS["detail"]
    overall = np.concatenate([c.motion[:, detail] for c in clips]).mean(0)
    for before, after in zip(clips, moved):
        assert np.allclose(after.motion[:, detail].mean(0), overall, atol=1e-5)
        centred = before.motion[:, detail] - before.motion[:, detail].mean(0)
        assert np.allclose(after.motion[:, detail] - after.motion[:, detail].mean(0), centred, atol=1e-5)
        assert np.array_equal(after.motion[:, :detail.start], before.motion[:, :detail.start])


# ---- the VQ-VAE ----

def test_quantizer_straight_through_passes_the_gradient_unchanged():
    torch.manual_seed(0)
    quantizer = Quantizer(VQConfig(codebook_size=16, code_dim=4))
    quantizer.eval()  # no data-dependent initialisation: the codebook stays as made
    z_e = torch.randn(3, W, 4, requires_grad=True)
    z_q, loss, idx = quantizer(z_e)
    assert torch.allclose(z_q.detach(), quantizer.codebook[idx].detach(), atol=1e-6)  # forward: the codes
    upstream = torch.randn_like(z_q)
    (z_q * upstream).sum().backward()
    assert torch.allclose(z_e.grad, upstream)  # backward: identity
    assert quantizer.codebook.grad is None  # the straight-through path gives the codebook nothing
    loss.backward()
    assert quantizer.codebook.grad is not None and quantizer.codebook.grad.abs().sum() > 0


def test_vqvae_shapes_and_commitment_weight():
    torch.manual_seed(0)
    config = VQConfig(d_model=16, layers=1, heads=2, codebook_size=32, code_dim=8, beta=0.25)
    vq = MotionVQVAE(181, W, config)
    x = torch.randn(5, W, 181)
    reconstruction, rec, vq_loss, idx = vq(x)
    assert reconstruction.shape == x.shape and idx.shape == (5, W)
    z_e = vq.encode(x)
    z_q = vq.quantizer.codebook[vq.quantizer.indices(z_e)]
    assert torch.allclose(vq_loss, 1.25 * torch.mean((z_e - z_q) ** 2), rtol=1e-4)  # codebook + beta commitment


def test_ema_codebook_moves_towards_its_assignments_and_resets_dead_codes():
    torch.manual_seed(0)
    quantizer = Quantizer(VQConfig(codebook_size=8, code_dim=2, ema=True, ema_decay=0.5))
    quantizer.train()
    data = torch.tensor([[5.0, 5.0]]).expand(1, 40, 2) + 0.01 * torch.randn(1, 40, 2)
    for _ in range(5):
        quantizer(data)
    used, perplexity = quantizer.usage_stats()
    assert 1 <= used <= 8 and 1.0 <= perplexity <= used
    assert not quantizer.codebook.requires_grad
    far = torch.full((1, 1, 2), -9.0)
    quantizer.reset_usage()
    quantizer.usage[0] = 1
    assert quantizer.reset_dead_codes(far) == 7
    assert torch.allclose(quantizer.codebook[1:], torch.full((7, 2), -9.0), atol=0.01)


# ---- the window transformer and its mask ----

def _window_model(seed=0):
    torch.manual_seed(seed)
    return WindowTransformer(code_dim=8, n_mels=80, window=W,
                             config=TransformerConfig(d_model=32, layers=3, heads=4, dropout=0.0)).eval()


def test_window_mask_forbids_motion_tokens_attending_to_audio_tokens():
    allowed = window_mask(W)
    assert allowed.shape == (2 * W, 2 * W)
    assert not allowed[W:, :W].any()  # motion -> audio: masked
    assert allowed[:W].all() and allowed[W:, W:].all()  # audio -> all, motion -> motion: full attention
    model = _window_model()
    audio, latents = torch.randn(2, W, 80), torch.randn(2, W, 8)
    predicted, attention = model(audio, latents, return_attention=True)
    assert predicted.shape == (2, W, 8) and len(attention) == 3
    for weights in attention:
        assert weights.shape == (2, 4, 2 * W, 2 * W)
        assert torch.all(weights[:, :, W:, :W] == 0)
        assert torch.all(weights[:, :, :W, :W] > 0) and torch.all(weights[:, :, :W, W:] > 0)
        assert torch.allclose(weights.sum(-1), torch.ones(2, 4, 2 * W))


def test_motion_positions_never_see_the_audio_in_any_layer():
    model = _window_model()
    captured = []
    for block in model.blocks:
        block.register_forward_hook(lambda module, inputs, output: captured.append(output[0]))
    audio = torch.randn(1, W, 80, requires_grad=True)
    latents = torch.randn(1, W, 8, requires_grad=True)
    model(audio, latents)
    assert [h.shape[1] for h in captured] == [2 * W, 2 * W, W]  # the last layer computes what is read only
    for hidden in captured[:-1]:  # every layer's motion positions: no gradient path to the audio
        (grad,) = torch.autograd.grad(hidden[:, W:].sum(), audio, retain_graph=True)
        assert torch.all(grad == 0)
    (grad_audio,) = torch.autograd.grad(captured[-1][:, :W].sum(), audio, retain_graph=True)
    assert grad_audio.abs().sum() > 0  # the audio positions do read the audio
    captured.clear()
    first = model(audio.detach(), latents.detach())
    motion_hidden = [h[:, W:].clone() for h in captured]
    captured.clear()
    second = model(audio.detach() + torch.randn_like(audio), latents.detach())
    for before, hidden in zip(motion_hidden, captured):
        assert torch.equal(before, hidden[:, W:])
    assert not torch.allclose(first, second)  # the prediction follows the audio...
    third = model(audio.detach(), latents.detach() + torch.randn_like(latents))
    assert not torch.allclose(first, third)  # ...and the current window's motion


def test_the_last_layer_left_at_the_audio_positions_predicts_as_the_whole_layer():
    """Only the audio positions of the last layer are read, so only they are computed; asking for
    the attention maps computes the whole layer, and the prediction must be the same either way."""
    model = _window_model()
    audio, latents = torch.randn(3, W, 80), torch.randn(3, W, 8)
    pruned = model(audio, latents)
    whole, attention = model(audio, latents, return_attention=True)
    assert attention[-1].shape == (3, 4, 2 * W, 2 * W)
    torch.testing.assert_close(pruned, whole, rtol=1e-6, atol=1e-6)


def test_frame_transformer_is_causal():
    torch.manual_seed(0)
    model = FrameTransformer(8, 80, 24, TransformerConfig(d_model=16, layers=2, heads=2, dropout=0.0)).eval()
    audio, previous = torch.randn(1, 24, 80), torch.randn(1, 24, 8)
    base = model(audio, previous)
    later = audio.clone()
    later[:, 10:] += 1.0
    changed = model(later, previous)
    assert torch.allclose(base[:, :10], changed[:, :10], atol=1e-6) and not torch.allclose(base[:, 10:], changed[:, 10:])


# ---- training, resume, eval ----

def _log_records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "train-log.jsonl").read_text().splitlines()]


def test_tiny_training_reduces_both_losses(run):
    records = _log_records(run)
    vq = [r for r in records if r["stage"] == "vqvae"]
    tr = [r for r in records if r["stage"] == "transformer"]
    assert len(vq) == 8 and len(tr) == 8
    for key in ("pose_rec", "mouth_rec"):
        assert vq[-1][key] < vq[0][key], key
    for key in ("pose_coef", "mouth_coef", "mouth_latent"):
        assert tr[-1][key] < tr[0][key], key
    assert vq[-1]["mouth_codes_used"] > 1 and vq[-1]["windows_per_s"] > 0 and vq[-1]["peak_memory_mb"] > 0
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        *(f"transformer-epoch-{e:04d}.pt" for e in range(1, 9)), *(f"vqvae-epoch-{e:04d}.pt" for e in range(1, 9))]


def test_checkpoints_every_few_epochs_and_resumes_from_the_last_one(samples, tmp_path):
    config = tiny(epochs=3)
    config = dataclasses.replace(config, vqvae_optim=dataclasses.replace(config.vqvae_optim, checkpoint_every=2),
                                 transformer_optim=dataclasses.replace(config.transformer_optim, checkpoint_every=2))
    whole = train(samples, config, tmp_path / "whole", log=lambda line: None)
    assert sorted(p.name for p in (tmp_path / "whole" / "checkpoints").iterdir()) == [
        "transformer-epoch-0002.pt", "transformer-epoch-0003.pt", "vqvae-epoch-0002.pt", "vqvae-epoch-0003.pt"]

    def stop_in_the_third_transformer_epoch(stage, epoch, step):
        if (stage, epoch) == ("transformer", 2):
            raise Killed

    with pytest.raises(Killed):
        train(samples, config, tmp_path / "broken", log=lambda line: None, on_step=stop_in_the_third_transformer_epoch)
    lines = []
    resumed = train(samples, config, tmp_path / "broken", log=lines.append)
    assert any("resuming after epoch 2" in line for line in lines)
    a, b = checkpoint.load(whole)["model"], checkpoint.load(resumed)["model"]
    assert all(torch.equal(a[key], b[key]) for key in a)


class Killed(Exception):
    pass


@pytest.mark.parametrize("ablation", ["full", "wo-both"])
def test_interrupted_training_resumes_to_identical_weights(samples, tmp_path, ablation):
    config = tiny(ablation, epochs=2)
    whole = train(samples, config, tmp_path / "whole", log=lambda line: None)

    def kill_at(stage, epoch):
        def hook(s, e, step):
            if (s, e, step) == (stage, epoch, 1):
                raise Killed
        return hook

    broken = tmp_path / "broken"
    with pytest.raises(Killed):  # mid-epoch in the VQ-VAE stage (nothing checkpointed yet)...
        train(samples, config, broken, log=lambda line: None, on_step=kill_at("vqvae", 0))
    with pytest.raises(Killed):  # ...then mid-epoch in the transformer stage, after its first epoch
        train(samples, config, broken, log=lambda line: None, on_step=kill_at("transformer", 1))
    lines = []
    resumed = train(samples, config, broken, log=lines.append)
    assert any("resuming after epoch 1" in line for line in lines)
    a = checkpoint.load(whole)["model"]
    b = checkpoint.load(resumed)["model"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_eval_reports_metrics_and_baselines(run, samples):
    report = evaluate(run, samples, split="test")
    assert report["subjects"] == ["synth-s004"] and report["clips"] == 2
    for name in ("model", "mean_motion", "nearest_neighbour", "vqvae_reconstruction"):
        row = report[name]
        for key in ("pose_l2", "mouth_l2", "jaw_l2", "detail_l2", "frechet", "diversity", "audio_jaw_r"):
            assert np.isfinite(row[key]), (name, key)
    assert report["mean_motion"]["diversity"] == 0.0 and report["mean_motion"]["audio_jaw_r"] == 0.0
    assert report["real"]["audio_jaw_r"] > 0.5  # the synthetic jaw follows the audio

    # By hand: the mean-motion baseline's jaw and pose errors are the test frames' distance from the
    # training frames' mean jaw and global rotation.
    def frames(split, channels):
        return np.concatenate([s["npz"]["pose"][:, channels] for s in samples if s["json"]["split"] == split])

    for name, channels in (("jaw_l2", slice(3, 6)), ("pose_l2", slice(0, 3))):
        train_mean = frames("train", channels).astype(np.float64).mean(0)
        expected = np.linalg.norm(frames("test", channels) - train_mean, axis=1).mean()
        assert report["mean_motion"][name] == pytest.approx(expected, rel=1e-4), name
    # What the codebooks keep of the real motion is closer to it than the mean is; the real clips vary.
    assert report["vqvae_reconstruction"]["mouth_l2"] < report["mean_motion"]["mouth_l2"]
    assert report["real"]["diversity"] > 0 and report["model"]["seconds"] > 0


@pytest.mark.parametrize("ablation", ["full", "wo-wint"])
def test_batched_prediction_is_each_clips_own(samples, tmp_path, ablation):
    """Eval predicts many clips in one pass: each clip's result must be what it gets alone (the
    window model stops a shorter clip at its end, the frame-causal one runs it on silence past
    its end and cuts that off)."""
    from vtfset.trainer import checkpoint
    from vtfset.trainer.data import load_clips

    out = train(samples, tiny(ablation, epochs=1), tmp_path / ablation, log=lambda line: None)
    model = checkpoint.load_model(out.parent)
    clips = load_clips(samples, "train", model.config.features)[:5]
    mels = [model.normaliser.mel(c.mel) for c in clips]
    assert len({len(m) for m in mels}) > 1  # clips of different lengths
    alone = [model.predict(m) for m in mels]
    together = model.predict_many(mels)
    for a, b in zip(alone, together):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, atol=1e-5)
    report = evaluate(out.parent, samples, split="test", baselines=False, device="cpu")
    assert report["device"] == "cpu" and report["model"]["windows_per_s"] > 0
    assert "windows/s on cpu" in format_report(report)


# ---- animate ----

def _write_mp3(path: Path, seconds: float, rate: int = 44100) -> None:
    t = np.arange(int(seconds * rate)) / rate
    left = 0.3 * np.sin(2 * np.pi * 220 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 4 * t))
    right = 0.3 * np.sin(2 * np.pi * 330 * t)
    stereo = np.stack([left, right]).astype(np.float32)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libmp3lame", rate=rate, layout="stereo")
        step = 1152
        for start in range(0, stereo.shape[1], step):
            frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(stereo[:, start:start + step]), format="fltp",
                                               layout="stereo")
            frame.sample_rate, frame.pts = rate, start
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_animate_a_stereo_mp3_writes_a_playable_mp4_with_audio(run, tmp_path, monkeypatch):
    from vtfset.trainer import animation

    seconds = 1.5
    mp3 = tmp_path / "speech.mp3"
    _write_mp3(mp3, seconds)
    audio = read_audio(mp3, 16000)
    assert abs(len(audio) / 16000 - seconds) < 0.06  # the mp3 decoder's padding is trimmed
    monkeypatch.setattr(animation, "PROGRESS_EVERY_S", 0.0)
    said = []
    video, npz = animate(run, mp3, tmp_path / "out" / "speech.mp4", log=said.append)
    assert said[0].startswith("predicting 45 frames") and any(line.startswith("rendered 10/") for line in said)
    with np.load(npz) as arrays:
        frames = len(arrays["pose"])
        assert arrays["pose"].shape == (frames, 6) and arrays["exp"].shape == (frames, 50)
        assert arrays["detail"].shape == (frames, 128) and abs(frames - seconds * 30) <= 2
    with av.open(str(video)) as container:
        assert container.streams.video[0].codec_context.name == "h264"
        assert container.streams.audio[0].codec_context.name == "aac"
        decoded = sum(1 for _ in container.decode(video=0))
    with av.open(str(video)) as container:
        samples = sum(f.samples for f in container.decode(audio=0))
        rate = container.streams.audio[0].rate
    assert decoded == frames
    assert abs(samples / rate - seconds) < 0.1


def test_eval_reads_the_training_split_in_a_second_process_to_the_same_report(run, samples, monkeypatch):
    beside_it = evaluate(run, samples, split="test")
    monkeypatch.setattr(sys, "platform", "darwin")  # no fork: the split is read and every row scored here
    here = evaluate(run, samples, split="test")
    timings = ("seconds", "realtime_factor", "windows_per_s")
    assert beside_it.keys() == here.keys()
    for name, row in here.items():
        if not isinstance(row, dict):
            assert beside_it[name] == row, name
            continue
        assert {k for k in beside_it[name] if k not in timings} == {k for k in row if k not in timings}, name
        for key, value in row.items():  # the threads differ: matrix products may round differently
            if key not in timings:
                assert beside_it[name][key] == (value if value is None else pytest.approx(value, rel=1e-5, abs=1e-9)), \
                    (name, key)


def test_the_second_process_reads_the_run_s_statistics_without_its_model(run, tmp_path):
    # What the process reading the training split loads of the run: the normaliser alone.
    read, built = checkpoint.load_normaliser(run), checkpoint.load_model(run).normaliser
    for name in ("motion_mean", "motion_scale", "mel_mean", "mel_std"):
        np.testing.assert_array_equal(getattr(read, name), getattr(built, name))
    bare = tmp_path / "bare"
    bare.mkdir()
    torch.save({"model": {}}, bare / "model.pt")
    with pytest.raises(TrainerError, match=r"model\.pt: weights lack the normalisation statistics"):
        checkpoint.load_normaliser(bare)


def test_a_bad_training_clip_read_in_the_second_process_is_eval_s_one_line_error(run, samples):
    bad = [dict(s, npz=dict(s["npz"])) for s in samples]
    victim = next(s for s in bad if s["json"]["split"] == "train")
    victim["npz"]["exp"] = victim["npz"]["exp"].copy()
    victim["npz"]["exp"][3, 0] = np.nan
    threads = torch.get_num_threads()
    with pytest.raises(TrainerError, match=rf"^sample {victim['__key__']}: its motion has 1 non-finite value\(s\), "
                                           "the first at frame 3"):
        evaluate(run, bad, split="test")
    assert torch.get_num_threads() == threads


# ---- errors and config ----

def test_missing_and_corrupt_checkpoints_give_one_line_errors(run, tmp_path, samples):
    broken = tmp_path / "broken-run"
    broken.mkdir()
    (broken / "run.json").write_text((run / "run.json").read_text())
    with pytest.raises(TrainerError, match="model.pt: checkpoint missing"):
        evaluate(broken, samples)
    (broken / "model.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(TrainerError, match="model.pt: corrupt or unreadable checkpoint") as error:
        evaluate(broken, samples)
    assert "\n" not in str(error.value) and isinstance(error.value, ValueError)
    torch.save(torch.zeros(3), broken / "model.pt")  # a weights-only file, but a bare tensor
    with pytest.raises(TrainerError, match="model.pt: not a trainer weights file .*found Tensor"):
        evaluate(broken, samples)
    truncated = tmp_path / "truncated-run"
    truncated.mkdir()
    (truncated / "run.json").write_text((run / "run.json").read_text())
    (truncated / "model.pt").write_bytes((run / "model.pt").read_bytes()[:2000])
    with pytest.raises(TrainerError, match="corrupt or unreadable"):
        animate(truncated, tmp_path / "none.wav", tmp_path / "x.mp4")
    with pytest.raises(TrainerError, match="not a trainer run"):
        evaluate(tmp_path / "nowhere", samples)
    # A corrupt epoch checkpoint stops a resume with the same kind of error.
    resumed = tmp_path / "resume"
    resumed.mkdir()
    (resumed / "checkpoints").mkdir()
    (resumed / "checkpoints" / "vqvae-epoch-0001.pt").write_bytes(b"\x00" * 64)
    with pytest.raises(TrainerError, match="vqvae-epoch-0001.pt: corrupt"):
        train(samples, tiny(), resumed, log=lambda line: None)
    torch.save(torch.zeros(3), resumed / "checkpoints" / "vqvae-epoch-0001.pt")
    with pytest.raises(TrainerError, match="vqvae-epoch-0001.pt: checkpoint does not fit"):
        train(samples, tiny(), resumed, log=lambda line: None)


def test_no_shards_is_a_clear_error(tmp_path):
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "--shards", str(tmp_path), "--config", "tiny", "--out", str(tmp_path / "r")])
    with pytest.raises(TrainerError, match="no train shards"):
        args.func(args)
    args = parser.parse_args(["train", "--shards", str(tmp_path / "nope"), "--out", str(tmp_path / "r2")])
    with pytest.raises(TrainerError, match="no such shard directory"):
        args.func(args)


def test_configs_presets_ablations_and_toml(tmp_path):
    assert load_config("paper").vqvae.layers == 12 and load_config("paper").vqvae.heads == 8
    assert load_config("paper").vqvae.codebook_size == 256 and load_config("paper").vqvae.code_dim == 256
    assert load_config("tiny-wo-dis").disentangled is False and load_config("tiny-wo-wint").model == "frame"
    path = tmp_path / "c.toml"
    path.write_text('base = "paper"\nwindow = 8\n[vqvae]\nema = true\n')
    config = load_config(path)
    assert config.window == 8 and config.vqvae.ema and config.vqvae.layers == 12
    path.write_text("[vqvae]\nlayerz = 3\n")
    with pytest.raises(TrainerError, match="vqvae.layerz: unknown key"):
        load_config(path)
    path.write_bytes(b"window = 8\n# \xff\xfe\n")
    with pytest.raises(TrainerError, match="not a text config \\(byte 13 is not UTF-8\\)"):
        load_config(path)
    # Each refusal names the file, the dotted key, the value and what is allowed.
    for text, words in (("[transformer_optim]\nlearning_rate = nan", "transformer_optim.learning_rate: got nan, "
                                                                      "expected finite numbers"),
                        ("[transformer_optim]\nlearning_rate = 0", "learning_rate: got 0, expected a value in "
                                                                    "\\(0.0, inf\\)"),
                        ("[transformer_optim]\ncheckpoint_every = 0", "checkpoint_every: got 0, expected a value in "
                                                                       "\\[1, inf\\)"),
                        ("[vqvae_optim]\nepochs = -3", "vqvae_optim.epochs: got -3"),
                        ("[vqvae_optim]\nbatch_size = 0", "vqvae_optim.batch_size: got 0"),
                        ("[vqvae_optim]\nlr_gamma = 0", "lr_gamma: got 0, expected a value in \\(0.0, 1.0\\]"),
                        ("[vqvae]\ncodebook_size = 0", "vqvae.codebook_size: got 0"),
                        ("[transformer]\ndropout = 2.0", "transformer.dropout: got 2.0, expected a value in "
                                                         "\\[0.0, 1.0\\)"),
                        ("[transformer]\ndropout = 1.0", "transformer.dropout: got 1.0"),
                        ("[vqvae]\nheads = 3", "vqvae.heads: got 3, expected a divisor of d_model \\(64\\)"),
                        ("[features]\nf_max = 9000", "features.f_max: got 9000.0, expected above f_min \\(20.0\\) "
                                                     "and at most half the sample rate \\(8000\\)"),
                        ("window = 100000", "window: got 100000, expected a value in \\[1, 1024\\]"),
                        (f"seed = {2**63 + 5}", "seed: got "),
                        ("[features]\nn_mels = 0", "features.n_mels: got 0"),
                        ("[features]\nfps = nan", "features.fps: got nan"),
                        ("[transformer_optim]\ngrad_clip = inf", "grad_clip: got inf"),
                        ("seed = inf", "seed: got inf \\(float\\), expected int"),  # was OverflowError
                        ("[vqvae]\nlayers = nan", "layers: got nan \\(float\\), expected int"),
                        ("[vqvae]\nlayers = 2.0", "layers: got 2.0 \\(float\\), expected int"),
                        ("amp = 1", "amp: got 1 \\(int\\), expected bool"),
                        ("model = \"frames\"", "model: got 'frames', expected one of 'window', 'frame'"),
                        ("vqvae = 3", "vqvae: got 3, expected a table"),
                        ("base = \"huge\"", "base: got 'huge', expected one of 'tiny', 'paper'")):
        path.write_text(text + "\n")
        with pytest.raises(TrainerError, match=words) as refused:
            load_config(path)
        assert str(refused.value).startswith(f"{path}: ") and "\n" not in str(refused.value), text
    # An int where a float is wanted is taken (as a float); the largest seed too.
    path.write_text(f"seed = {2**63 - 1}\n[transformer_optim]\nlearning_rate = 1\n")
    config = load_config(path)
    assert config.seed == 2**63 - 1 and config.transformer_optim.learning_rate == 1.0
    assert isinstance(config.transformer_optim.learning_rate, float)
    # Presets and ablations made in Python are checked the same way.
    with pytest.raises(pydantic.ValidationError):
        dataclasses.replace(preset("tiny"), window=0)
    repo = Path(__file__).resolve().parent.parent / "pipelines"
    # The shipped trainer recipes are the presets they name, key for key.
    for name, same_as in (("train-tiny", "tiny"), ("train-paper", "paper"), ("train-tiny-wo-dis", "tiny-wo-dis"),
                          ("train-tiny-wo-wint", "tiny-wo-wint"), ("train-tiny-wo-both", "tiny-wo-both")):
        shipped, expected = load_config(repo / f"{name}.toml"), load_config(same_as)
        assert dataclasses.replace(shipped, name=expected.name) == expected, name


def test_commands_train_and_eval_on_shards(samples, tmp_path, capsys):
    from vtfset.trainer.synthetic import write_sample_shards

    shards = write_sample_shards(samples, tmp_path / "shards")
    config = tmp_path / "small.toml"
    config.write_text('name = "small"\n[vqvae]\nd_model = 16\nlayers = 1\nheads = 2\ncodebook_size = 32\n'
                      'code_dim = 8\n[transformer]\nd_model = 16\nlayers = 1\nheads = 2\n'
                      '[vqvae_optim]\nepochs = 1\n[transformer_optim]\nepochs = 1\n')
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command"))
    run_dir = tmp_path / "run"
    args = parser.parse_args(["train", "--shards", str(shards), "--config", str(config), "--out", str(run_dir)])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "train small: 6 clips" in out and "windows/s" in out and "ETA" in out and (run_dir / "model.pt").is_file()
    args = parser.parse_args(["eval", "--run", str(run_dir), "--shards", str(shards), "--json"])
    assert args.func(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["split"] == "test" and report["clips"] == 2 and "nearest_neighbour" in report
    # The field's vertex-space figures beside the coefficient ones, for the model and every baseline.
    for row in ("model", "mean_motion", "nearest_neighbour", "vqvae_reconstruction"):
        assert report[row]["lve_mm"] > 0 and report[row]["mod_mm"] >= 0 and report[row]["fdd_mm"] >= 0, row
    assert "ba" in report["model"] and "ba" in report["real"] and "millimetres" in report["vertex_metrics"]
    # Training again with another config into the same run folder is refused, not silently mixed.
    args = parser.parse_args(["train", "--shards", str(shards), "--config", "tiny", "--out", str(run_dir)])
    with pytest.raises(TrainerError, match="another config"):
        args.func(args)


def test_eval_on_flame_clips_needs_flame_region_masks_and_then_reports_the_vertex_metrics(run, samples, tmp_path):
    """Clips whose coefficients drive a deca pack's FLAME head: without FLAME's region masks the
    vertex metrics are unavailable (and say what to pass), never guessed; with the pack and the
    masks they are measured on that head."""
    from test_vertex_metrics import flame_pack

    pack, masks, _ = flame_pack(tmp_path / "pack")
    flame_samples = [{**s, "json": {**s["json"], "pack": {"name": "deca-test", "kind": "deca"}}} for s in samples]
    report = evaluate(run, flame_samples, split="test")
    assert report["vertex_metrics"].startswith("unavailable") and "--regions FLAME_masks.pkl" in report["vertex_metrics"]
    assert "lve_mm" not in report["model"] and report["model"]["mouth_l2"] > 0  # the coefficient figures stay
    report = evaluate(run, flame_samples, split="test", pack=pack, regions=masks)
    for row in ("model", "mean_motion", "nearest_neighbour", "vqvae_reconstruction"):
        assert report[row]["lve_mm"] > 0 and report[row]["mod_mm"] >= 0 and report[row]["fdd_mm"] >= 0, row
    assert "deca pack's head" in report["vertex_metrics"] and str(masks) in report["vertex_metrics"]
    with pytest.raises(TrainerError, match="needs --pack DIR"):
        evaluate(run, flame_samples, split="test", regions=masks)
    with pytest.raises(TrainerError, match="a deca pack, but the clips' coefficients drive the standin head"):
        evaluate(run, samples, split="test", pack=pack)
    with pytest.raises(TrainerError, match="whose regions vtfset defines itself"):
        evaluate(run, samples, split="test", regions=masks)


def test_ablation_rows_give_the_mean_and_spread_over_seeds():
    from vtfset.trainer.ablation import markdown, summarise

    row = summarise([{"mouth_l2": 1.0, "below_mean": 0.30, "ba": None}, {"mouth_l2": 3.0, "below_mean": 0.34, "ba": 0.5}])
    assert row["mouth_l2"] == 2.0 and row["mouth_l2_sd"] == pytest.approx(2 ** 0.5)
    assert row["below_mean_min"] == 0.30 and "ba" not in row  # a figure one seed lacks is not averaged
    table = markdown({"rows": {"full": row}, "real": {"diversity": 1.0, "audio_jaw_r": 0.9, "ba": 0.4}})
    assert "| 2 ± 1.4 |" in table and "| 32.0% ± 2.8 |" in table


def test_non_finite_data_a_loss_gone_nan_and_a_bad_device_stop_in_one_line(samples, tmp_path):
    import copy

    bad = copy.deepcopy(samples)
    victim = next(s for s in bad if s["json"].get("split", "train") == "train")
    name = "exp"
    victim["npz"][name] = np.array(victim["npz"][name], dtype=np.float32)
    victim["npz"][name][5, 0] = np.nan
    with pytest.raises(TrainerError, match=rf"sample {victim['__key__']}: its motion has 1 non-finite value.*frame 5"):
        train(bad, tiny(epochs=1), tmp_path / "nan", log=lambda line: None)
    assert not (tmp_path / "nan").exists(), "a refused start leaves no run folder to block the rerun"
    for device, words in (("bogus", "not a torch device"), ("cuda", "sees no CUDA device"), ("meta", "cpu or cuda")):
        if device == "cuda" and torch.cuda.is_available():
            continue
        with pytest.raises(TrainerError, match=words):
            train(samples, tiny(epochs=1), tmp_path / device, log=lambda line: None, device=device)
        assert not (tmp_path / device).exists(), "a refused start leaves no run folder"



def _rewritten(shard: Path, change) -> None:
    """The shard with change(info, data) -> (info, data) applied to every member."""
    import io
    import tarfile

    with tarfile.open(shard) as tar:
        members = [change(info, tar.extractfile(info).read()) for info in tar.getmembers()]
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w") as tar:
        for info, data in members:
            info.size = len(data) if info.isreg() else 0
            tar.addfile(info, io.BytesIO(data) if info.isreg() else None)
    shard.write_bytes(out.getvalue())


def _json_edit(edit):
    def change(info, data):
        return (info, json.dumps(edit(json.loads(data))).encode()) if info.name.endswith(".json") else (info, data)
    return change


def _link_member(info, data):
    if info.name.endswith(".flac"):
        import tarfile

        link = tarfile.TarInfo(info.name)
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        return link, b""
    return info, data


def _renamed(info, data):
    info.name = "../" + info.name
    return info, data


@pytest.mark.parametrize("damage", ["truncated", "empty", "not a tar", "a link member", "bad audio", "json a list",
                                    "fps a string", "a ../ key", "a key twice"])
def test_damaged_or_hostile_shards_stop_train_in_one_line_before_anything_is_written(tmp_path, capsys, damage):
    """Shards without an index (the trainer then reads train/*.tar as they are), damaged or made by
    hand: `vtfset train` refuses in one line, exit 2, and leaves no run folder."""
    import shutil

    from dataset_fixtures import ClipSpec, write_dataset
    from vtfset.cli import main

    root = tmp_path / "shards"
    write_dataset(root, [ClipSpec("a-v00-000", "alice", "train", 12), ClipSpec("b-v00-000", "bob", "train", 14)],
                  tmp_path / "work")
    (root / "index.json").unlink()
    (shard,) = root.glob("train/*.tar")
    if damage in ("truncated", "empty", "not a tar"):
        shard.write_bytes({"truncated": shard.read_bytes()[:3000], "empty": b"", "not a tar": b"garbage" * 100}[damage])
    elif damage == "a key twice":
        shutil.copy(shard, shard.with_name("train-000001.tar"))
    else:
        _rewritten(shard, {"a link member": _link_member,
                           "bad audio": lambda i, d: (i, b"not flac" * 8 if i.name.endswith(".flac") else d),
                           "json a list": _json_edit(lambda meta: [meta]),
                           "fps a string": _json_edit(lambda meta: {**meta, "fps": "thirty"}),
                           "a ../ key": _renamed}[damage])
    out = tmp_path / "run"
    assert main(["train", "--shards", str(root), "--config", "tiny", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists(), "a refused start leaves no run folder"


def test_the_trainer_refuses_another_format_version_and_a_sample_rejected_in_qa(tmp_path):
    """Even where index.json vouches for the bytes (its checksums re-made by hand)."""
    import hashlib

    from dataset_fixtures import ClipSpec, write_dataset
    from vtfset.trainer.data import load_clips

    root = tmp_path / "shards"
    write_dataset(root, [ClipSpec("a-v00-000", "alice", "train", 12), ClipSpec("b-v00-000", "bob", "train", 14)],
                  tmp_path / "work")
    index = json.loads((root / "index.json").read_text())
    (root / "index.json").write_text(json.dumps({**index, "format_version": 99}))
    with pytest.raises(TrainerError, match="format_version 99, expected one of"):
        load_clips(root, "train", FeatureConfig())
    (entry,) = index["shards"]
    shard = root / entry["path"]
    _rewritten(shard, _json_edit(lambda meta: {**meta, "qa": {"verdict": "rejected", "flags": []}}
                                 if meta["key"] == "a-v00-000" else meta))
    entry.update(sha256=hashlib.sha256(shard.read_bytes()).hexdigest(), bytes=shard.stat().st_size)
    (root / "index.json").write_text(json.dumps(index))
    with pytest.raises(TrainerError, match="sample a-v00-000 was rejected in QA"):
        load_clips(root, "train", FeatureConfig())


@pytest.mark.parametrize("text, words", [
    (b'{"config": [1]}', "its config is a list"),
    (b"\xff\xfe", "not a trainer run file"),
    (b'{"config": {"seed": 1e400}}', "run.json: seed: got inf \\(float\\), expected int"),
    (b'{"config": {"vqvae": 3}}', "run.json: vqvae: got 3, expected a table of vqvae settings"),
])
def test_a_tampered_run_json_is_one_line_in_eval(samples, tmp_path, text, words):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run.json").write_bytes(text)
    with pytest.raises(TrainerError, match=words) as error:
        evaluate(tmp_path / "run", samples)
    assert "\n" not in str(error.value)


def test_a_loss_gone_non_finite_stops_training_before_the_step(samples, tmp_path, monkeypatch):
    from vtfset.trainer import training

    real = training._vqvae_loss
    calls = []

    def diverging(model, batch, config):
        losses, z = real(model, batch, config)
        calls.append(1)
        if len(calls) == 2:
            losses = {**losses, "pose_rec": losses["pose_rec"] * float("nan")}
        return losses, z

    monkeypatch.setattr(training, "_vqvae_loss", diverging)
    with pytest.raises(TrainerError, match=r"vqvae epoch 1 step 2: the loss is nan \(pose_rec nan"):
        train(samples, tiny(epochs=2), tmp_path / "diverged", log=lambda line: None)


def test_frechet_distance_matches_the_closed_form_and_the_matrix_square_root():
    from scipy import linalg

    from vtfset.trainer.metrics import frechet_distance

    # Diagonal covariances: FD = |mu_p - mu_r|^2 + sum_i (a_i + b_i - 2 sqrt(a_i b_i)).
    p = np.array([[1.0, 0], [-1, 0], [0, 2], [0, -2]])  # mean 0, covariance diag(2/3, 8/3)
    r = 3 * p + 1                                          # mean (1, 1), covariance 9x
    expected = 2 + 4 * (2 / 3 + 8 / 3)
    assert frechet_distance([p[:2], p[2:]], [r], np.ones(2)) == pytest.approx(expected, abs=1e-4)
    # Covariances that do not commute: the textbook tr(A + B - 2 sqrtm(A B)).
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(200, 5)), rng.normal(size=(300, 5)) @ rng.normal(size=(5, 5)) + 0.5
    cov_a, cov_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    textbook = np.sum((a.mean(0) - b.mean(0)) ** 2) + np.trace(cov_a + cov_b - 2 * np.real(linalg.sqrtm(cov_a @ cov_b)))
    assert frechet_distance([a], [b], np.ones(5)) == pytest.approx(textbook, rel=1e-5)
