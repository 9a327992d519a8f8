"""Each `vtfset bench` kind runs end to end on small inputs and reports the figures
docs/benchmarks.md quotes. (The figures themselves come from full-size runs, never from a test.)"""

from __future__ import annotations

import json

import pytest

from vtfset.bench import KINDS
from vtfset.cli import main
from vtfset.synth.corpus import CorpusConfig

pytestmark = pytest.mark.slow

SMALL_CORPUS = CorpusConfig(subjects=3, utterances=1, seconds=(1.5, 1.5), seed=11)  # a subject per split


def test_every_kind_has_a_smoke_test_here():
    assert set(KINDS) == {"media", "encoder", "accuracy", "render", "pipeline", "fit", "eval"}


def test_eval_bench_times_the_whole_eval_and_batched_against_one_clip_at_a_time(tmp_path):
    from vtfset.bench.eval import bench_eval, eval_text
    from vtfset.trainer.synthetic import SyntheticConfig

    corpus = SyntheticConfig(subjects=3, utterances=2, seconds=(1.5, 2.5), test_subjects=1, val_subjects=1)
    result = bench_eval(tmp_path, corpus, repeats=1, device="cpu")
    assert result["test_clips"] == 2 and result["train_clips"] == 2 and result["device"] == "cpu"
    assert result["test_windows"] >= result["test_clips"] * 4  # clips of 1.5-2.5 s, windows of 12 frames
    assert result["evaluate_s"] > result["reading_s"] > 0 and result["batched_speedup"] > 0
    assert "one clip at a time" in eval_text(result) and "whole evaluate" in eval_text(result)
    again = bench_eval(tmp_path, corpus, repeats=1, device="cpu")  # the inputs are kept, not made again
    assert again["test_frames"] == result["test_frames"]
    assert len(list(tmp_path.glob("eval-run-*/model.pt"))) == 1


def test_pipeline_bench_reports_throughput_stages_and_memory(tmp_path, capsys):
    from vtfset.bench.pipeline import bench_pipeline, pipeline_text

    result = bench_pipeline(tmp_path, videos=3, seconds=2.0, repeats=1)  # three subjects fill the three splits
    assert result["source_frames"] == 180 and result["end_to_end_fps"] > 0 and result["clips"] == 3
    assert {"probe", "track", "crop", "encode", "fit", "smooth", "shard"} <= set(result["stage_wall_s"])
    assert 0 < result["encoder_busy_share"] <= 1 and result["peak_memory_mb"]["runner"] > 0
    # Each stage's own rate (its frames over its busy seconds): the tracker sees every source frame
    # in less than the whole run, so it runs faster than the run does end to end.
    rates = result["stage_frames_per_s"]
    assert {"track", "crop", "encode"} <= set(rates) and rates["track"]["busy"] >= result["end_to_end_fps"]
    assert "end to end: 180 source frames" in pipeline_text(result) and "stage rates" in pipeline_text(result)


def test_media_bench_reports_rates_parts_and_the_memory_ratio(tmp_path):
    from vtfset.bench.media import bench_media, media_text

    result = bench_media(tmp_path, repeats=1, long_seconds=4, short_seconds=2)
    assert result["media_fps"] > 0 and set(result["parts_fps"]) == {"decode", "detect", "warp", "encode"}
    assert result["peak_memory_mb"]["ratio"] > 0
    assert "frames/s" in media_text(result)


def test_encoder_bench_reports_the_stage_against_the_bare_session(tmp_path):
    from vtfset.bench.encoder import bench_encoder, encoder_text

    result = bench_encoder(tmp_path, repeats=1, deca_sized=False)
    standin = result["models"]["standin"]
    assert standin["fp32"]["limit_fps"] > 0 and standin["int8"]["limit_fps"] > 0 and standin["int8_speedup"] > 0
    assert "standin" in encoder_text(result)


def test_accuracy_and_fit_benches_score_against_the_truth(tmp_path):
    from vtfset.bench.accuracy import accuracy_text, bench_accuracy
    from vtfset.bench.fit import bench_fit, fit_text

    accuracy = bench_accuracy(tmp_path / "accuracy", SMALL_CORPUS)
    assert accuracy["clips"] == 3 and "raw (encode)" in accuracy["results"]
    assert accuracy["results"]["raw (encode)"]["global_deg"]["median"] >= 0
    assert "constant mean" in accuracy_text(accuracy)
    fit = bench_fit(tmp_path / "fit", tmp_path / "accuracy" / "corpus", repeats=1)
    assert fit["clips"] == 3 and fit["fit_frames_per_s"] > 0 and set(fit["truth"]) == {"encoder", "fit"}
    assert "fit" in fit_text(fit)


def test_a_workdir_the_benches_did_not_make_is_refused_and_a_cut_cache_is_rebuilt(tmp_path, capsys):
    from vtfset.bench.common import MARKER, bench_video, claim_folder, usable_video

    mine = tmp_path / "my-project"
    (mine / "work-0").mkdir(parents=True)
    (mine / "work-0" / "notes.txt").write_text("not the bench's")
    assert main(["bench", "media", "--workdir", str(mine)]) == 2
    assert "was not made by vtfset bench" in capsys.readouterr().err
    assert (mine / "work-0" / "notes.txt").is_file() and not (mine / MARKER).exists()  # untouched

    folder = tmp_path / "bench"
    claim_folder(folder)
    claim_folder(folder)  # its own folder again: fine
    video = bench_video(folder, 1)
    video.write_bytes(video.read_bytes()[:2000])  # a bench killed while it wrote the cache
    assert not usable_video(video)
    assert usable_video(bench_video(folder, 1))  # rebuilt, not measured as it was


def test_render_bench_through_the_command_line(capsys):
    assert main(["bench", "render", "--json", "--repeats", "1"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames_per_s"] > 0 and result["sampled_frames"] > 0
