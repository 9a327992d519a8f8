"""vtfset.dataset: identity, splits, sample encoding, shards, validation, statistics and readers."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import tarfile
import textwrap
from pathlib import Path

import numpy as np
import pytest

from dataset_fixtures import FPS, ClipSpec, clip_members, clip_specs, write_dataset
from vtfset.dataset.config import IdentityConfig, ReaderConfig, ShardConfig, WindowConfig
from vtfset.dataset.format import (SAMPLE_RATE, SampleError, build_sample, decode_audio, encode_flac, encode_json,
                                   encode_npz, read_wav_pcm, from_pcm16)
from vtfset.dataset.identity import subject_identity
from vtfset.dataset.reader import iter_samples, windows
from vtfset.dataset.shards import ShardWriter, read_index, shard_order, write_index
from vtfset.dataset.split import SplitError, SubjectInfo, assign_splits, split_sizes
from vtfset.dataset.stats import dataset_card, dataset_stats, to_markdown, write_stats
from vtfset.dataset.validate import validate

RATIOS = {"train": 0.8, "val": 0.1, "test": 0.1}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, list[ClipSpec]]:
    """Four subjects in three splits, two clips each; a small size target gives several train shards."""
    base = tmp_path_factory.mktemp("dataset")
    specs = clip_specs(subjects=4, clips_per_subject=2)
    write_dataset(base / "shards", specs, base / "work", ShardConfig(target_bytes=150_000))
    return base / "shards", specs


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tar_paths(root: Path) -> list[Path]:
    return sorted(root.glob("*/*.tar"))


# --- identity --------------------------------------------------------------------------------------

def test_identity_flags_a_mislabelled_clip_and_no_genuine_one():
    rng = np.random.default_rng(3)
    person = rng.normal(0, 0.8, 100), rng.normal(0, 0.8, 50)
    clips = {}
    for c in range(5):  # per-frame identities with the encoder's frame-to-frame noise and a per-clip bias
        bias_shape, bias_tex = rng.normal(0, 0.03, 100), rng.normal(0, 0.05, 50)
        clips[f"good-{c}"] = (person[0] + bias_shape + rng.normal(0, 0.05, (40, 100)),
                              person[1] + bias_tex + rng.normal(0, 0.05, (40, 50)))
    clips["other-person"] = (rng.normal(0, 0.8, (40, 100)), rng.normal(0, 0.8, (40, 50)))
    result = subject_identity(clips, IdentityConfig())
    assert result["flagged"] == ["other-person"]
    assert result["assessable"] and result["n_clips"] == 6
    assert all(result["clips"][f"good-{c}"]["distance"] < 2.5 for c in range(5))
    assert result["clips"]["other-person"]["distance"] > 10
    # The median over clips ignores the wrong one.
    assert np.abs(result["shape"] - person[0]).mean() < 0.05
    assert result["shape"].dtype == np.float32 and result["spread_tex"].shape == (50,)
    from vtfset.dataset.identity import identity_json
    assert json.loads(json.dumps(identity_json(result)))["flagged"] == ["other-person"]


def test_identity_with_too_few_clips_flags_nothing():
    rng = np.random.default_rng(0)
    clips = {"a": (rng.normal(size=100), rng.normal(size=50)), "b": (rng.normal(size=100), rng.normal(size=50))}
    result = subject_identity(clips)
    assert not result["assessable"] and result["flagged"] == []


# --- splits ----------------------------------------------------------------------------------------

def _subjects(n: int) -> dict[str, SubjectInfo]:
    return {f"spk{i:03d}": SubjectInfo(clips=1 + i % 4, seconds=30.0 + 7 * (i % 5)) for i in range(n)}


def test_splits_are_deterministic_disjoint_and_sized_by_the_ratios():
    subjects = _subjects(200)
    a = assign_splits(subjects, RATIOS, seed=7)
    assert a == assign_splits(dict(reversed(list(subjects.items()))), RATIOS, seed=7)
    assert set(a) == set(subjects) and set(a.values()) == set(RATIOS)
    sizes = split_sizes(subjects, a)
    total = sum(s["hours"] for s in sizes.values())
    for split, ratio in RATIOS.items():
        assert abs(sizes[split]["hours"] / total - ratio) < 0.02, sizes
    assert sum(s["subjects"] for s in sizes.values()) == 200
    assert sum(s["clips"] for s in sizes.values()) == sum(s.clips for s in subjects.values())
    assert assign_splits(subjects, RATIOS, seed=8) != a


def test_adding_a_subject_moves_few_others():
    subjects = _subjects(200)
    before = assign_splits(subjects, RATIOS, seed=1)
    after = assign_splits({**subjects, "newcomer": SubjectInfo(2, 40.0)}, RATIOS, seed=1)
    moved = [s for s in before if before[s] != after[s]]
    assert len(moved) <= 4, moved


def test_manifest_pins_are_honoured():
    subjects = _subjects(30)
    subjects["spk000"] = SubjectInfo(1, 30.0, forced_split="test")
    subjects["spk001"] = SubjectInfo(1, 30.0, forced_split="val")
    a = assign_splits(subjects, RATIOS, seed=0)
    assert a["spk000"] == "test" and a["spk001"] == "val"
    with pytest.raises(SplitError, match="spk002.*'holdout'"):
        assign_splits({**subjects, "spk002": SubjectInfo(1, 1.0, forced_split="holdout")}, RATIOS)


def test_three_subjects_fill_three_splits_and_two_cannot():
    three = assign_splits(_subjects(3), RATIOS, seed=0)
    assert sorted(three.values()) == ["test", "train", "val"]
    with pytest.raises(SplitError) as error:
        assign_splits(_subjects(2), RATIOS, seed=0)
    message = str(error.value)
    assert "would be empty" in message and "2 subject(s)" in message and "3 split(s)" in message
    assert assign_splits(_subjects(2), {"train": 0.9, "val": 0.1, "test": 0.0}, seed=0)


def test_a_manifest_with_too_few_subjects_is_refused_before_any_media_work(tmp_path, capsys):
    from vtfset.cli import main
    from vtfset.manifest import Video, write_manifest_csv
    from vtfset.recipe import recipe_path

    for name in ("a", "b"):
        (tmp_path / f"{name}.mp4").write_bytes(b"never opened: the run is refused first")
    one = [Video("a", str(tmp_path / "a.mp4"), "alice"), Video("b", str(tmp_path / "b.mp4"), "alice")]
    write_manifest_csv(tmp_path / "one.csv", one)
    work = tmp_path / "work"
    assert main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(tmp_path / "one.csv"),
                 "--workdir", str(work)]) == 2
    err = capsys.readouterr().err
    assert "1 subject(s)" in err and "would be empty" in err, err
    assert not list(work.glob("probe/*/record.json")), "no video may be probed before the refusal"
    pinned = [Video("a", str(tmp_path / "a.mp4"), "alice", split="train"),
              Video("b", str(tmp_path / "b.mp4"), "alice", split="test")]
    write_manifest_csv(tmp_path / "pinned.csv", pinned)
    assert main(["run", "--pipeline", str(recipe_path("demo")), "--manifest", str(tmp_path / "pinned.csv"),
                 "--workdir", str(tmp_path / "work2")]) == 2
    assert "subject alice" in capsys.readouterr().err



def test_a_run_the_workspace_disk_cannot_hold_is_refused_before_any_media_work(tmp_path, capsys, astronaut_videos):
    import shutil

    from vtfset.cli import main
    from vtfset.manifest import Video, write_manifest_csv
    from vtfset.recipe import recipe_path

    rows = [Video(name, str(astronaut_videos[0]), name) for name in ("a", "b", "c")]
    write_manifest_csv(tmp_path / "m.csv", rows)
    free_mb = shutil.disk_usage(tmp_path).free / 1e6
    recipe = tmp_path / "big.toml"  # as if each video wrote more than the disk has
    recipe.write_text(recipe_path("demo").read_text().replace(
        "[probe]\n", f"[probe]\nworkspace_mb_per_video = {min(free_mb, 1e6):.0f}\n", 1))
    work = tmp_path / "work"
    assert main(["run", "--pipeline", str(recipe), "--manifest", str(tmp_path / "m.csv"), "--workdir", str(work)]) == 2
    err = capsys.readouterr().err
    assert "3 new video(s)" in err and "GB free" in err and "--workdir on a larger disk" in err, err
    assert not list(work.glob("probe/*/record.json")), "no video may be probed before the refusal"


# --- sample encoding -------------------------------------------------------------------------------

def test_flac_and_npz_bytes_reproduce_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    samples = (0.5 * np.sin(np.arange(8000) / 7) + 0.01 * rng.normal(size=8000)).astype(np.float32)
    first, second = encode_flac(samples, SAMPLE_RATE), encode_flac(samples, SAMPLE_RATE)
    assert first == second
    assert b"Lavf" not in first and b"Lavc" not in first  # no FFmpeg version in the stream
    decoded, rate = decode_audio(first, "flac")
    assert rate == SAMPLE_RATE and len(decoded) == 8000
    from vtfset.media.audio import read_wav, write_wav
    write_wav(tmp_path / "a.wav", samples, SAMPLE_RATE)
    assert np.array_equal(decoded, np.maximum(read_wav(tmp_path / "a.wav")[0], -1.0))  # lossless from the wav
    assert np.array_equal(decode_audio(encode_flac(read_wav_pcm(tmp_path / "a.wav")[0], SAMPLE_RATE), "flac")[0],
                          decoded)

    arrays = {"b": rng.normal(size=(4, 3)).astype(np.float32), "a": np.arange(5, dtype=np.float64)}
    data = encode_npz(arrays)
    assert data == encode_npz(dict(reversed(list(arrays.items()))))
    with np.load(__import__("io").BytesIO(data)) as z:
        assert z.files == ["a", "b"] and np.array_equal(z["b"], arrays["b"])


def test_build_sample_refuses_misaligned_audio_and_bad_keys(tmp_path):
    spec = ClipSpec("k1-000", "s1", "train", 30)
    members = clip_members(spec, tmp_path)
    assert set(members) == {"json", "npz", "flac"}
    meta = json.loads(members["json"])
    assert meta["frames"] == 30 and meta["audio_samples"] == 16000 and meta["fps"] == 30.0
    coefficients = {k: np.zeros((30, w), np.float32) for k, w in
                    {"shape": 100, "tex": 50, "exp": 50, "pose": 6, "cam": 3, "light": 27, "detail": 128}.items()}
    arrays = {**coefficients, **{"raw_" + k: v for k, v in coefficients.items()}, "identity_shape": np.zeros(100),
              "identity_tex": np.zeros(50), "crop_transform": np.zeros((30, 3, 3)), "landmarks": np.zeros((30, 5, 2))}
    base = {**meta}
    short = (np.zeros(15990, np.float32), SAMPLE_RATE)
    with pytest.raises(SampleError, match="15990 audio samples for 30 frames.*expected 16000"):
        build_sample(base, short, arrays)
    with pytest.raises(SampleError, match="no dots"):
        build_sample({**base, "key": "a.b"}, (np.zeros(16000), SAMPLE_RATE), arrays)
    with pytest.raises(SampleError, match="pose has shape"):
        build_sample(base, (np.zeros(16000), SAMPLE_RATE), {**arrays, "pose": np.zeros((30, 3))})
    with pytest.raises(SampleError, match="array raw_detail is missing"):
        build_sample(base, (np.zeros(16000), SAMPLE_RATE), {k: v for k, v in arrays.items() if k != "raw_detail"})


# --- shards ----------------------------------------------------------------------------------------

def test_shards_have_fixed_headers_and_sorted_members(dataset):
    root, specs = dataset
    index = read_index(root)
    assert [s["split"] for s in index["shards"]].count("train") >= 2  # the size target split train
    assert index["splits"]["train"]["samples"] == sum(s.split == "train" for s in specs)
    for path in _tar_paths(root):
        with tarfile.open(path) as tar:
            members = tar.getmembers()
        for m in members:
            assert (m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) == (0, 0, 0, "", "", 0o644)
        names = [m.name for m in members]
        keys = list(dict.fromkeys(n.split(".")[0] for n in names))
        assert names == [f"{k}.{e}" for k in keys for e in ("flac", "json", "npz")]
    assert not list(root.rglob("*.tmp"))


def test_rebuild_gives_identical_sha256(dataset, tmp_path):
    root, specs = dataset
    write_dataset(tmp_path / "again", specs, tmp_path / "work", ShardConfig(target_bytes=150_000))
    assert [_sha(p) for p in _tar_paths(root)] == [_sha(p) for p in _tar_paths(tmp_path / "again")]
    assert (root / "index.json").read_bytes() == (tmp_path / "again" / "index.json").read_bytes()


def test_a_failing_writer_leaves_no_partial_shard(tmp_path):
    specs = [ClipSpec(f"s{i}-000", "s", "train", 30) for i in range(4)]
    members = {s.key: clip_members(s, tmp_path) for s in specs}
    with pytest.raises(RuntimeError, match="disk gone"):
        with ShardWriter(tmp_path / "out" / "train", "train", ShardConfig(max_samples=2)) as writer:
            for i, spec in enumerate(specs):
                if i == 3:
                    raise RuntimeError("disk gone")
                writer.write(spec.key, members[spec.key])
    # The first shard (two samples) was finished; the second, open when the error came, is gone.
    assert [p.name for p in (tmp_path / "out" / "train").iterdir()] == ["train-000000.tar"]
    assert [s.samples for s in writer.shards] == [2]
    assert len(list(iter_samples(tmp_path / "out" / "train"))) == 2


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, {tests!r})
    from dataset_fixtures import ClipSpec, clip_members
    from vtfset.dataset.shards import ShardWriter
    work = Path({work!r})
    specs = [ClipSpec(f"s{{i}}-000", "s", "train", 30) for i in range(3)]
    with ShardWriter(Path({out!r}) / "train", "train") as writer:
        for spec in specs:
            writer.write(spec.key, clip_members(spec, work))
            print("wrote", spec.key, flush=True)
            if spec.key == "s1-000":
                time.sleep(60)  # killed here, mid-shard
""")


def test_sigkill_mid_shard_leaves_no_final_shard_and_a_rerun_gives_the_same_bytes(tmp_path):
    out = tmp_path / "out"
    script = _KILLED_WRITER.format(tests=str(Path(__file__).parent), work=str(tmp_path / "w1"), out=str(out))
    (tmp_path / "w1").mkdir()
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        for line in process.stdout:
            if "s1-000" in line:
                break
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL
    left = [p.name for p in (out / "train").iterdir()]
    assert not any(name.endswith(".tar") for name in left), left
    assert left and all(name.startswith(".train-000000.tar.") and name.endswith(".tmp") for name in left)

    # The rerun clears the stale temporary file and writes what an uninterrupted run writes.
    specs = [ClipSpec(f"s{i}-000", "s", "train", 30) for i in range(3)]
    for target in (out, tmp_path / "clean"):
        with ShardWriter(target / "train", "train") as writer:
            for spec in specs:
                writer.write(spec.key, clip_members(spec, tmp_path))
    assert [p.name for p in (out / "train").iterdir()] == ["train-000000.tar"]
    assert _sha(out / "train" / "train-000000.tar") == _sha(tmp_path / "clean" / "train" / "train-000000.tar")


def test_duplicate_keys_are_refused_by_the_writer(tmp_path):
    spec = ClipSpec("dup-000", "s", "train", 10)
    members = clip_members(spec, tmp_path)
    with pytest.raises(SampleError, match="written twice"):
        with ShardWriter(tmp_path / "o" / "train", "train") as writer:
            writer.write(spec.key, members)
            writer.write(spec.key, members)
    assert not list((tmp_path / "o" / "train").iterdir())


# --- readers ---------------------------------------------------------------------------------------

def test_webdataset_reads_every_sample_and_the_tarfile_reader_agrees(dataset):
    import webdataset as wds

    from vtfset.dataset.format import decode_sample

    root, specs = dataset
    urls = [str(p) for p in _tar_paths(root)]
    by_wds = {}
    for raw in wds.WebDataset(urls, shardshuffle=False, empty_check=False):
        members = {k: v for k, v in raw.items() if not k.startswith("__")}
        by_wds[raw["__key__"]] = decode_sample(members, raw["__key__"])
    assert sorted(by_wds) == sorted(s.key for s in specs)
    by_tarfile = {s["__key__"]: s for s in iter_samples(root)}
    assert sorted(by_tarfile) == sorted(by_wds)
    for key, sample in by_tarfile.items():
        other = by_wds[key]
        assert sample["json"] == other["json"] and sample["sample_rate"] == other["sample_rate"] == SAMPLE_RATE
        assert sample["npz"].keys() == other["npz"].keys()
        for name, value in sample["npz"].items():
            assert value.dtype == other["npz"][name].dtype and np.array_equal(value, other["npz"][name])
        assert np.array_equal(sample["audio"], other["audio"])
        assert sample["audio"].dtype == np.float32 and len(sample["audio"]) == sample["json"]["audio_samples"]
    # The arrays are the ones written, and the audio is the clip's audio.wav.
    spec = specs[0]
    from dataset_fixtures import clip_arrays, write_clip_audio
    arrays = clip_arrays(spec)
    sample = by_tarfile[spec.key]
    assert np.array_equal(sample["npz"]["exp"], arrays["exp"])
    assert np.allclose(sample["npz"]["raw_exp"], arrays["exp"] + np.float32(0.01))
    assert np.array_equal(sample["npz"]["time"], np.arange(spec.frames) / FPS)
    pcm, _ = read_wav_pcm(write_clip_audio(root.parent / "check.wav", spec.frames))
    assert np.array_equal(sample["audio"], from_pcm16(pcm))
    assert len(list(iter_samples(root, split="val"))) == sum(s.split == "val" for s in specs)


def test_a_reader_asking_for_some_arrays_gets_those_arrays_unchanged(dataset):
    """The trainer reads three of a sample's arrays: it gets them as written, and no others."""
    root, _ = dataset
    whole = {s["__key__"]: s for s in iter_samples(root)}
    some = {s["__key__"]: s for s in iter_samples(root, arrays=("exp", "pose", "not-there"))}
    assert some.keys() == whole.keys()
    for key, sample in some.items():
        assert sorted(sample["npz"]) == ["exp", "pose"]
        for name in ("exp", "pose"):
            assert np.array_equal(sample["npz"][name], whole[key]["npz"][name])
        assert np.array_equal(sample["audio"], whole[key]["audio"]) and sample["json"] == whole[key]["json"]


def test_windows_are_time_aligned_and_the_last_is_padded():
    n, fps = 29, 30.0
    audio = np.arange(round(n * SAMPLE_RATE / fps), dtype=np.float32)  # each sample holds its own index
    pose = np.arange(n, dtype=np.float32)[:, None] * np.ones(6, np.float32)
    sample = {"__key__": "k", "json": {"fps": fps, "frames": n}, "npz": {"pose": pose}, "audio": audio,
              "sample_rate": SAMPLE_RATE}
    got = list(windows(sample, WindowConfig(window=12, stride=12, arrays=("pose",))))
    assert [w["start"] for w in got] == [0, 12, 24]
    assert [w["frames"] for w in got] == [12, 12, 5]
    for w in got:
        assert w["pose"].shape == (12, 6) and w["audio"].shape == (6400,)
        a0 = round(w["start"] * SAMPLE_RATE / fps)
        real = int(w["audio_mask"].sum())
        assert np.array_equal(w["audio"][:real], audio[a0:a0 + real])
        assert np.array_equal(w["pose"][w["mask"], 0], np.arange(w["start"], w["start"] + w["frames"]))
    last = got[-1]
    assert last["mask"].sum() == 5 and not last["pose"][5:].any()
    assert last["audio_mask"].sum() == len(audio) - round(24 * SAMPLE_RATE / fps)
    assert [w["start"] for w in windows(sample, WindowConfig(12, 12, pad_last=False, arrays=("pose",)))] == [0, 12]
    assert [w["start"] for w in windows(sample, WindowConfig(12, 6, arrays=("pose",)))] == [0, 6, 12, 18]


def _window_ids(dataset) -> list[tuple[str, int]]:
    return [(w["__key__"], int(w["start"])) for w in dataset]


def test_shard_dataset_yields_every_window_once_across_workers_and_nodes(dataset, monkeypatch):
    import torch

    from vtfset.dataset.reader import ShardDataset

    root, specs = dataset
    config = ReaderConfig(windows=WindowConfig(window=12, stride=12, pad_last=True))
    expected = sorted((s.key, start) for s in specs for start in range(0, s.frames, 12))
    single = ShardDataset(root, "train", config)
    train = sorted(e for e in expected if e[0] in {s.key for s in specs if s.split == "train"})
    first = _window_ids(single)
    assert sorted(first) == train
    assert first == _window_ids(single)  # same seed and epoch, same order
    single.set_epoch(1)
    assert sorted(_window_ids(single)) == train

    loader = torch.utils.data.DataLoader(ShardDataset(root, None, config), batch_size=None, num_workers=2)
    assert sorted((w["__key__"], int(w["start"])) for w in loader) == expected
    batch = next(iter(torch.utils.data.DataLoader(ShardDataset(root, "train", config), batch_size=2)))
    assert batch["exp"].shape == (2, 12, 50) and batch["audio"].shape == (2, 6400) and batch["mask"].dtype == torch.bool

    halves = []
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        halves.append(_window_ids(ShardDataset(root, "train", config)))
    assert halves[0] and halves[1] and not set(halves[0]) & set(halves[1])
    assert sorted(halves[0] + halves[1]) == train


# --- validation ------------------------------------------------------------------------------------

def test_a_clean_dataset_validates(dataset):
    root, _ = dataset
    assert validate(root) == []


def test_a_dataset_without_a_train_split_is_a_problem(tmp_path):
    """A dataset whose train split was emptied (every clip of it rejected) must not pass as valid:
    the trainer would find nothing."""
    specs = [s for s in clip_specs() if s.split != "train"]
    write_dataset(tmp_path / "d", specs, tmp_path / "work")
    problems = [str(p) for p in validate(tmp_path / "d")]
    assert problems == ["index.json: split: no 'train' split (the index lists 'test', 'val'): a trainer finds "
                        "nothing to train on"]


def _copy(root: Path, tmp_path: Path) -> Path:
    import shutil
    return Path(shutil.copytree(root, tmp_path / "copy"))


def test_every_reader_reads_only_what_the_index_vouches_for(dataset, tmp_path):
    """iter_samples and ShardDataset (not only the trainer) refuse a shard the index does not list,
    a shard whose bytes changed, another format_version, and a key seen twice, in one DatasetRefused."""
    import shutil

    from vtfset.dataset.reader import DatasetRefused, ShardDataset

    root = _copy(dataset[0], tmp_path)
    readers = (lambda: list(iter_samples(root, "train")), lambda: ShardDataset(root, "train"))
    test_shard = next(p for p in _tar_paths(root) if p.parent.name == "test")
    leaked = root / "train" / "train-leaked.tar"
    shutil.copy(test_shard, leaked)
    for read in readers:
        with pytest.raises(DatasetRefused, match="train-leaked.tar: in .* but not in .*index.json; a shard the index"):
            read()
    leaked.unlink()
    victim = next(p for p in _tar_paths(root) if p.parent.name == "train")
    original = victim.read_bytes()
    victim.write_bytes(original[:1000] + bytes([original[1000] ^ 1]) + original[1001:])
    for read in readers:
        with pytest.raises(DatasetRefused, match="sha256 .* the shard changed after the dataset was written"):
            read()
    victim.write_bytes(original)
    index = json.loads((root / "index.json").read_text())
    (root / "index.json").write_text(json.dumps({**index, "format_version": 99}))
    for read in readers:
        with pytest.raises(DatasetRefused, match="format_version 99, expected one of"):
            read()
    (root / "index.json").write_text(json.dumps(index))
    assert len(list(iter_samples(root, "train"))) == index["splits"]["train"]["samples"]
    shutil.copy(test_shard, leaked)
    with pytest.raises(DatasetRefused, match="train-leaked.tar: in .* but not in"):
        list(iter_samples(root / "train"))  # a dataset's split folder named directly: the index still rules
    leaked.unlink()
    with pytest.raises(DatasetRefused, match="a second time; each clip is in a dataset once"):
        list(iter_samples([victim, victim]))  # bare shards: no index, the same samples twice


def test_a_flipped_byte_in_the_audio_is_caught_even_under_new_checksums():
    """FFmpeg decodes past a damaged FLAC frame; the MD5 of the signal in FLAC's own header is
    checked, so a sample whose audio changed is refused even when the shard's sha256 was re-made."""
    audio = (0.3 * np.sin(np.arange(3 * SAMPLE_RATE) / 10)).astype(np.float32)
    data = encode_flac(audio, SAMPLE_RATE)
    assert decode_audio(data, "flac")[0].shape == audio.shape
    for position in range(64, len(data), len(data) // 12):
        damaged = bytearray(data)
        damaged[position] ^= 0x10
        with pytest.raises(SampleError, match="flac: "):
            decode_audio(bytes(damaged), "flac")
    twelve_bit = bytearray(data)  # STREAMINFO byte 12's low bit and byte 13's top 4: bits per sample - 1
    twelve_bit[8 + 12] = (twelve_bit[8 + 12] & 0xFE) | (11 >> 4)
    twelve_bit[8 + 13] = (twelve_bit[8 + 13] & 0x0F) | ((11 & 0xF) << 4)
    with pytest.raises(SampleError, match="expected 16-bit samples, the stream has 12-bit"):
        decode_audio(bytes(twelve_bit), "flac")


def test_one_flipped_byte_is_caught(dataset, tmp_path):
    root = _copy(dataset[0], tmp_path)
    shard = _tar_paths(root)[0]
    data = bytearray(shard.read_bytes())
    data[700] ^= 0x01  # inside the first member's data
    shard.write_bytes(bytes(data))
    problems = validate(root)
    name = shard.relative_to(root).as_posix()
    assert any(p.kind == "checksum" and p.shard == name for p in problems), problems
    assert all(p.shard == name for p in problems)


def test_a_subject_leak_and_a_duplicate_key_are_caught(tmp_path):
    specs = [ClipSpec("a-v00-000", "alice", "train", 12), ClipSpec("b-v00-000", "bob", "val", 12),
             ClipSpec("a-v01-000", "alice", "test", 12), ClipSpec("c-v00-000", "carol", "test", 12)]
    write_dataset(tmp_path / "leak", specs, tmp_path / "w")
    problems = validate(tmp_path / "leak")
    leaks = [p for p in problems if p.kind == "leak"]
    assert len(leaks) == 1 and "'alice'" in leaks[0].message and "test" in leaks[0].message
    assert "train" in leaks[0].message and len(problems) == 1

    # The same key in two splits: a duplicate (and, here, a leak of its subject).
    specs = [ClipSpec("same-000", "dan", "train", 12), ClipSpec("same-000", "erin", "val", 12)]
    write_dataset(tmp_path / "dup", specs, tmp_path / "w")
    problems = validate(tmp_path / "dup")
    assert [(p.kind, p.shard, p.key) for p in problems] == [("duplicate", "val/val-000000.tar", "same-000")]


def _write_raw(root: Path, members_by_key: dict[str, dict[str, bytes]], split: str = "train") -> None:
    """A shard of any members, even ones ShardWriter refuses, and an index that lists it."""
    from io import BytesIO

    from vtfset.dataset.shards import ShardInfo

    path = root / split / f"{split}-000000.tar"
    path.parent.mkdir(parents=True)
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tar:
        for key, members in members_by_key.items():
            for extension in sorted(members):
                info = tarfile.TarInfo(f"{key}.{extension}")
                info.size = len(members[extension])
                tar.addfile(info, BytesIO(members[extension]))
    subjects = set()
    for members in members_by_key.values():
        try:
            subjects.add(json.loads(members["json"])["subject"])
        except (ValueError, TypeError, KeyError):  # a json the test made malformed
            pass
    write_index(root, [ShardInfo(f"{split}/{path.name}", split, len(members_by_key), path.stat().st_size,
                                 _sha(path), sorted(subjects))])


def test_schema_shape_nonfinite_and_alignment_problems_name_shard_and_key(tmp_path):
    good = clip_members(ClipSpec("ok-000", "s1", "train", 15), tmp_path)
    arrays = dict(np.load(__import__("io").BytesIO(good["npz"])))
    meta = json.loads(good["json"])

    nan = dict(arrays)
    nan["exp"] = nan["exp"].copy()
    nan["exp"][7, 3] = np.nan
    wide = {**arrays, "pose": np.zeros((15, 5), np.float32)}
    no_raw = {k: v for k, v in arrays.items() if k != "raw_detail"}
    samples = {
        "nan-000": {**good, "json": encode_json({**meta, "key": "nan-000", "video_id": "nan"}), "npz": encode_npz(nan)},
        "wide-000": {**good, "json": encode_json({**meta, "key": "wide-000", "video_id": "wide"}), "npz": encode_npz(wide)},
        "noraw-000": {**good, "json": encode_json({**meta, "key": "noraw-000", "video_id": "noraw"}), "npz": encode_npz(no_raw)},
        "long-000": {**good, "json": encode_json({**meta, "key": "long-000", "video_id": "long", "frames": 16}),
                     "npz": encode_npz(arrays)},
        "nojson-000": {"npz": good["npz"], "flac": good["flac"], "json": b"{not json"},
        "leaky-000": {**good, "json": encode_json({**meta, "key": "leaky-000", "video_id": "leaky", "split": "val"})},
        "dot": {**good, "json": encode_json({**meta, "key": "dot"}), "v2.npz": good["npz"]},
    }
    _write_raw(tmp_path / "bad", samples)
    problems = {(p.key, p.kind): p for p in validate(tmp_path / "bad")}
    assert all(p.shard == "train/train-000000.tar" for p in problems.values())
    assert "row 7" in problems[("nan-000", "nonfinite")].message
    assert "pose is float32 (15, 5), expected float32 (15, 6)" in problems[("wide-000", "array")].message
    assert "lacks raw_detail" in problems[("noraw-000", "array")].message
    assert ("long-000", "alignment") in problems  # 16 frames claimed, 15 frames of audio
    assert ("nojson-000", "schema") in problems
    assert "split 'val' in a shard of split 'train'" in problems[("leaky-000", "schema")].message
    assert "member dot.v2.npz: a dot in its key" in problems[("dot", "member")].message


def test_a_zip_bomb_or_a_forged_array_shape_is_a_problem_not_a_memory_error(tmp_path):
    """Checked before anything is decompressed: validate stays within its memory, the readers
    refuse the sample naming it."""
    import io
    import resource
    import zipfile

    from vtfset.dataset.format import SampleError, decode_sample

    def npz_of(shape, zeros: int, compress) -> bytes:
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": shape})
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w", compression=compress) as archive, \
                archive.open("exp.npy", "w", force_zip64=True) as member:
            member.write(header.getvalue())
            block = bytes(2**24)
            for start in range(0, zeros, len(block)):  # streamed, so the test itself stays small
                member.write(block[:zeros - start])
        return out.getvalue()

    good = clip_members(ClipSpec("ok-000", "s1", "train", 15), tmp_path)
    meta = json.loads(good["json"])
    bomb = npz_of((150_000_000,), 600_000_000, zipfile.ZIP_DEFLATED)  # 600 MB of zeros in under 1 MB
    forged = npz_of((10**12,), 16, zipfile.ZIP_STORED)
    assert len(bomb) < 2_000_000
    samples = {name: {**good, "json": encode_json({**meta, "key": name, "video_id": name[:-4]}), "npz": data}
               for name, data in (("bomb-000", bomb), ("forged-000", forged))}
    _write_raw(tmp_path / "hostile", samples)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    problems = {(p.key, p.kind): p.message for p in validate(tmp_path / "hostile")}
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024 < 300 * 2**20
    assert "over the limit" in problems[("bomb-000", "array")]
    assert "its header declares (1000000000000,)" in problems[("forged-000", "array")]
    with pytest.raises(SampleError, match="forged-000: cannot decode its json or npz"):
        decode_sample(samples["forged-000"], "forged-000")


def test_arrays_a_sample_declares_are_checked_and_undeclared_ones_refused(tmp_path):
    good = clip_members(ClipSpec("ok-000", "s1", "train", 15), tmp_path)
    arrays = dict(np.load(__import__("io").BytesIO(good["npz"])))
    meta = json.loads(good["json"])
    listed = {"fit_residual_px": {"dtype": "float32", "shape": [], "stage": "fit"}}
    extra = {**arrays, "fit_residual_px": np.ones(15, np.float32)}
    samples = {
        "declared-000": {**good, "json": encode_json({**meta, "key": "declared-000", "video_id": "declared", "arrays": listed}),
                         "npz": encode_npz(extra)},
        "undeclared-000": {**good, "json": encode_json({**meta, "key": "undeclared-000", "video_id": "undeclared"}), "npz": encode_npz(extra)},
        "short-000": {**good, "json": encode_json({**meta, "key": "short-000", "video_id": "short", "arrays": listed}),
                      "npz": encode_npz({**arrays, "fit_residual_px": np.ones(14, np.float32)})},
        "missing-000": {**good, "json": encode_json({**meta, "key": "missing-000", "video_id": "missing", "arrays": listed})},
    }
    _write_raw(tmp_path / "declared", samples)
    problems = {(p.key, p.kind): p.message for p in validate(tmp_path / "declared")}
    assert not [k for k in problems if k[0] == "declared-000"], problems
    assert "arrays the format does not define: ['fit_residual_px']" in problems[("undeclared-000", "array")]
    assert "fit_residual_px is float32 (14,), expected float32 (15,)" in problems[("short-000", "array")]
    assert "npz lacks fit_residual_px" in problems[("missing-000", "array")]


def test_a_shard_missing_from_disk_or_the_index_is_reported(dataset, tmp_path):
    root = _copy(dataset[0], tmp_path)
    victim = _tar_paths(root)[-1]
    victim.rename(victim.with_name("stray-000009.tar"))
    kinds = {(p.kind, p.shard) for p in validate(root)}
    relative = victim.relative_to(root).as_posix()
    assert ("index", relative) in kinds
    assert ("index", victim.with_name("stray-000009.tar").relative_to(root).as_posix()) in kinds



@pytest.mark.parametrize("where", ["relative", "absolute", "link"])
def test_a_shard_path_that_leaves_the_dataset_is_never_opened(dataset, tmp_path, where):
    """index.json's shard paths are confined to the dataset: `../`, an absolute path or a link to a
    file elsewhere is a validate problem and a refusal of the readers and stats, never a read."""
    from vtfset.trainer.config import FeatureConfig
    from vtfset.trainer.data import load_clips
    from vtfset.trainer.errors import TrainerError

    root = _copy(dataset[0], tmp_path)
    index = json.loads((root / "index.json").read_text())
    entry = next(e for e in index["shards"] if e["split"] == "val")
    outside = tmp_path / "outside" / "val" / Path(entry["path"]).name
    outside.parent.mkdir(parents=True)
    (root / entry["path"]).rename(outside)  # the same bytes, so checksums and sizes still agree
    if where == "link":
        (root / entry["path"]).symlink_to(outside)
    else:
        entry["path"] = "../outside/" + entry["path"] if where == "relative" else str(outside)
        (root / "index.json").write_text(json.dumps(index))
    problems = [p for p in validate(root) if p.shard == entry["path"]]
    assert problems and problems[0].kind == "index" and "leaves the dataset folder" in problems[0].message
    with pytest.raises(ValueError, match="is outside the dataset folder"):
        list(iter_samples(root, "val"))
    with pytest.raises(ValueError, match="is outside the dataset folder"):
        dataset_stats(root)
    with pytest.raises(TrainerError, match="is outside the dataset folder"):  # the same reader
        load_clips(root, "val", FeatureConfig())


@pytest.mark.parametrize("index, expected", [
    ([1, 2], "a JSON list, expected the index object"),
    ({"shards": 5}, "expected 'shards' a list"),
    ({"splits": 5}, "expected 'shards' a list"),
    ({"splits": {"train": 5}}, "expected 'shards' a list"),
    ({"shards": [5]}, "shard entry 5: expected path, split"),
    ({"shards": [{"path": ["train"], "split": "train"}]}, "expected path, split"),
])
def test_a_malformed_index_is_a_validate_problem_and_a_one_line_refusal(dataset, tmp_path, capsys, index, expected):
    from vtfset.cli import main

    root = _copy(dataset[0], tmp_path)
    good = json.loads((root / "index.json").read_text())
    (root / "index.json").write_text(json.dumps({**good, **index} if isinstance(index, dict) else index))
    problems = validate(root)
    assert any(expected in p.message for p in problems), problems
    assert main(["stats", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


# --- statistics ------------------------------------------------------------------------------------

def test_stats_on_the_tiny_set(dataset, tmp_path):
    root, specs = dataset
    stats = dataset_stats(root, name="tiny")
    t = stats["table1"]
    assert (t["Subjects"], t["Sentences"]) == (4, 8)
    assert t["Hours"] == round(sum(s.frames for s in specs) / FPS / 3600, 4)
    assert (t["Mouth movement"], t["Detailed shape"], t["Head pose"], t["In-the-wild"]) == ("yes", "yes", "yes", "yes")
    assert stats["splits"]["train"]["clips"] == 4 and stats["splits"]["val"]["subjects"] == 1
    assert sum(stats["histograms"]["clip_seconds"]["counts"]) == 8
    assert stats["qa"]["verdicts"] == {"accepted": 8}
    markdown = to_markdown(stats)
    assert "| tiny | 4 | 8 |" in markdown and "| train | 2 | 4 |" in markdown
    assert "| Subjects | 4 |" in dataset_card(stats)
    written = write_stats(root, tmp_path / "stats", name="tiny")
    assert written["table1"] == t
    for name in ("stats.json", "stats.md", "card.md", "clip_length.png", "head_pose_range.png"):
        assert (tmp_path / "stats" / name).stat().st_size > 0
    assert (tmp_path / "stats" / "clip_length.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stats_say_no_motion_when_the_data_holds_none(tmp_path):
    spec = ClipSpec("still-000", "s1", "train", 20)
    members = clip_members(spec, tmp_path, meta_extra={"synthetic": True})
    arrays = dict(np.load(__import__("io").BytesIO(members["npz"])))
    for name in ("pose", "detail", "raw_pose", "raw_detail"):
        arrays[name] = np.zeros_like(arrays[name])
    _write_raw(tmp_path / "still", {spec.key: {**members, "npz": encode_npz(arrays)}})
    t = dataset_stats(tmp_path / "still")["table1"]
    assert (t["Mouth movement"], t["Detailed shape"], t["Head pose"], t["In-the-wild"]) == ("no", "no", "no", "no")


def test_stats_refuse_a_frame_count_the_arrays_do_not_hold(tmp_path):
    """The hours come from the json's frame count: a count of 9 million for a 20-frame clip must not
    become 9,259,259 hours in Table 1."""
    spec = ClipSpec("liar-000", "s1", "train", 20)
    members = clip_members(spec, tmp_path)
    meta = json.loads(members["json"])
    _write_raw(tmp_path / "liar", {spec.key: {**members, "json": encode_json({**meta, "frames": 9_000_000})}})
    with pytest.raises(ValueError, match="liar-000: not a valid sample .*9000000 frames, its arrays hold 20"):
        dataset_stats(tmp_path / "liar")


@pytest.mark.parametrize("edit", [
    {"fps": 0}, {"fps": "30"}, {"subject": ["s1"]}, {"qa": 5}, {"split": None}, "json list", "npz not a zip",
])
def test_stats_on_a_malformed_sample_is_one_line_naming_it(tmp_path, capsys, edit):
    from vtfset.cli import main

    good = clip_members(ClipSpec("bad-000", "s1", "train", 15), tmp_path)
    meta = json.loads(good["json"])
    if edit == "json list":
        members = {**good, "json": encode_json([meta])}
    elif edit == "npz not a zip":
        members = {**good, "npz": b"not a zip"}
    else:
        members = {**good, "json": encode_json({k: v for k, v in {**meta, **edit}.items() if v is not None})}
    _write_raw(tmp_path / "ds", {"bad-000": members})
    assert validate(tmp_path / "ds"), "validate lists it (and never raises)"
    assert main(["stats", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err
    assert "bad-000: not a valid sample" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


@pytest.mark.parametrize("damage", ["truncated", "not a tar", "index not json", "index of another format",
                                    "another format_version"])
def test_stats_on_a_damaged_dataset_is_one_line(dataset, tmp_path, capsys, damage):
    from vtfset.cli import main

    root = _copy(dataset[0], tmp_path)
    shard = _tar_paths(root)[0]
    if damage == "truncated":
        shard.write_bytes(shard.read_bytes()[:5000])
    elif damage == "not a tar":
        shard.write_bytes(b"garbage")
    elif damage == "index not json":
        (root / "index.json").write_text("[1, 2")
    elif damage == "another format_version":
        (root / "index.json").write_text(json.dumps({**read_index(root), "format_version": "x"}))
    else:
        (root / "index.json").write_text('{"shards": 5}')
    assert main(["stats", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and "shards validate" in err, err


def test_shard_order_depends_on_keys_and_seed_only():
    keys = [f"k{i}" for i in range(20)]
    assert shard_order(keys, 0) == shard_order(list(reversed(keys)), 0)
    assert shard_order(keys, 0) != shard_order(keys, 1) and sorted(shard_order(keys, 0)) == sorted(keys)


# --- truth shards ----------------------------------------------------------------------------------

@pytest.mark.slow  # renders a corpus
def test_truth_shards_of_a_tiny_synth_corpus(tmp_path):
    from vtfset.dataset.from_truth import write_truth_shards
    from vtfset.heads.camera import crop_to_pixels, project_orthographic
    from vtfset.heads.standin import load_standin
    from vtfset.synth.corpus import CorpusConfig, write_corpus
    from vtfset.synth.truth import load_truth

    corpus = tmp_path / "corpus"
    write_corpus(corpus, CorpusConfig(subjects=3, utterances=1, size=(192, 112), seconds=(1.0, 1.0)))
    shards = write_truth_shards(corpus, tmp_path / "shards", RATIOS, seed=0)
    assert sorted(s.split for s in shards) == ["test", "train", "val"]
    assert validate(tmp_path / "shards") == []
    samples = {s["__key__"]: s for s in iter_samples(tmp_path / "shards")}
    assert sorted(samples) == ["synth-s001-u01-000", "synth-s002-u01-000", "synth-s003-u01-000"]

    head = load_standin().head
    for key, sample in samples.items():
        truth, meta = load_truth(corpus / "truth" / f"{key[:-4]}.npz")
        assert sample["json"]["coefficients"] == "truth" and sample["json"]["synthetic"] is True
        assert sample["json"]["subject"] == meta["subject_id"] and sample["json"]["source"] == meta["video"]
        for name in ("shape", "tex", "exp", "pose", "cam", "light", "detail"):
            assert np.array_equal(sample["npz"][name], truth[name]), name
        assert not any(name.startswith("raw_") for name in sample["npz"])
        assert np.array_equal(sample["npz"]["identity_shape"], truth["shape"][0])
        # The audio is the video's track on the frames' grid: as long as the frames, and speech-loud.
        assert len(sample["audio"]) == round(meta["frames"] * SAMPLE_RATE / meta["fps"])
        assert 0.01 < np.sqrt(np.mean(sample["audio"] ** 2)) < 0.7
        # The camera projects the head's five landmarks where the crop-space landmarks are.
        frames = [0, len(truth["pose"]) - 1]
        vertices = head.vertices(truth["shape"][frames], truth["exp"][frames], truth["pose"][frames])
        points = head.landmarks5.locate(vertices)
        projected = crop_to_pixels(project_orthographic(points, truth["cam"][frames])[..., :2], 512) - 0.5
        assert np.abs(projected - sample["npz"]["landmarks"][frames]).max() < 0.05

    rebuilt = write_truth_shards(corpus, tmp_path / "again", RATIOS, seed=0)
    assert [s.sha256 for s in rebuilt] == [s.sha256 for s in shards]
    assert dataset_stats(tmp_path / "shards")["table1"]["In-the-wild"] == "no"


def test_qa_gate_keeps_rejected_clips_out_and_counts():
    from vtfset.dataset.shards import admit_clips

    verdicts = {"a": "accepted", "b": "rejected", "c": "unreviewed", "d": "accepted"}
    assert admit_clips(verdicts, include_unreviewed=True) == (
        ["a", "c", "d"], {"accepted": 2, "unreviewed": 1, "rejected": 1, "unreviewed_left_out": 0})
    assert admit_clips(verdicts, include_unreviewed=False)[0] == ["a", "d"]
    assert admit_clips(verdicts, include_unreviewed=False)[1]["unreviewed_left_out"] == 1
    with pytest.raises(SampleError, match="'maybe'"):
        admit_clips({"e": "maybe"})


def test_long_keys_reproduce_and_webdataset_reads_them(tmp_path):
    import webdataset as wds

    spec = ClipSpec("v" * 150 + "-000", "s", "train", 10)
    members = clip_members(spec, tmp_path)
    digests = []
    for name in ("a", "b"):
        with ShardWriter(tmp_path / name / "train", "train") as writer:
            writer.write(spec.key, members)
        digests.append(writer.shards[0].sha256)
    assert digests[0] == digests[1]
    shard = str(tmp_path / "a" / "train" / "train-000000.tar")
    assert [s["__key__"] for s in wds.WebDataset(shard, shardshuffle=False)] == [spec.key]
    assert [s["__key__"] for s in iter_samples(shard)] == [spec.key]


def _tiny_mp4(frames: int) -> bytes:
    import io

    import av

    buffer = io.BytesIO()
    with av.open(buffer, "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width = stream.height = 64
        stream.pix_fmt = "yuv420p"
        for i in range(frames):
            image = np.full((64, 64, 3), 8 * i, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return buffer.getvalue()


def test_an_mp4_member_travels_and_its_frame_count_is_checked(tmp_path):
    spec = ClipSpec("vid-000", "s1", "train", 10)
    right = clip_members(spec, tmp_path, mp4=_tiny_mp4(10))
    wrong = clip_members(ClipSpec("bad-000", "s1", "train", 10), tmp_path, mp4=_tiny_mp4(7))
    _write_raw(tmp_path / "ds", {"bad-000": wrong, "vid-000": right})
    problems = validate(tmp_path / "ds")
    assert [(p.key, p.kind) for p in problems] == [("bad-000", "member")]
    assert "7 frames, json frames 10" in problems[0].message
    sample = next(s for s in iter_samples(tmp_path / "ds") if s["__key__"] == "vid-000")
    assert sample["mp4"] == right["mp4"]


def test_a_key_that_is_not_its_clips_id_is_caught_from_format_version_3(tmp_path):
    specs = [ClipSpec("sub-v00-000", "s1", "train", 12), ClipSpec("sub-v01-c00", "s1", "train", 12)]
    write_dataset(tmp_path / "d", specs, tmp_path / "w")
    problems = validate(tmp_path / "d")
    assert [(p.kind, p.key) for p in problems] == [("schema", "sub-v01-c00")]
    assert "sub-v01-<clip number, 3 digits>" in problems[0].message
    # A version-2 dataset keyed the old way (truth shards used -c00) stays valid.
    index = json.loads((tmp_path / "d" / "index.json").read_text())
    (tmp_path / "d" / "index.json").write_text(json.dumps({**index, "format_version": 2}))
    assert validate(tmp_path / "d") == []


def test_the_card_and_table_say_which_pack_made_the_coefficients():
    """A dataset made with the stand-in pack says its coefficients are the stand-in head's, not
    FLAME's; one made with a deca pack does not (issue 43)."""
    from vtfset.dataset.stats import TABLE1_COLUMNS, made_by

    standin = {"packs": {"standin standin 2": 6}}
    assert "standin standin 2 (6 clips)" in made_by(standin) and "not FLAME's" in made_by(standin)
    assert "not FLAME's" not in made_by({"packs": {"deca deca 1": 3}})
    stats = {"name": "d", "table1": dict.fromkeys(TABLE1_COLUMNS, 0), "coefficients": {}, "splits": {}, "vtfset_version": "x",
             "fingerprint": "f", "qa": {"verdicts": {}, "flags": {}}, **standin}
    assert "stand-in head's parameters" in dataset_card(stats)


def test_stats_refuses_a_shard_listed_twice_instead_of_counting_it_twice(dataset, tmp_path):
    root, _ = dataset
    copy = _copy(root, tmp_path)
    index = json.loads((copy / "index.json").read_text())
    index["shards"].append(index["shards"][0])
    (copy / "index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match="the sample is also in .*listed twice"):
        dataset_stats(copy)
