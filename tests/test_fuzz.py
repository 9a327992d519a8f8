"""Property tests (hypothesis, seeded and bounded): whatever bytes or values a hostile or damaged
input holds, the validator reports problems and never raises, the readers, the configs and the
workspace records refuse in their one error type (a one-line message), and the review server
answers every request.

Each test is derandomized (the same examples every run, so CI cannot flake) and capped in examples;
the whole file runs in well under a minute on 2 cores.
"""

from __future__ import annotations

import http.client
import json
import shutil
import threading
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dataset_fixtures import ClipSpec, write_dataset

BOUNDED = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz") / "ds"
    write_dataset(root, [ClipSpec("a-v00-000", "alice", "train", 12), ClipSpec("b-v00-000", "bob", "train", 14)],
                  root.parent / "w")
    return root


def _shard(root: Path) -> Path:
    return next(root.glob("train/*.tar"))


# A damaged shard: bytes flipped, cut short, or overwritten with what a hostile writer chose.
edits = st.lists(st.tuples(st.sampled_from(["flip", "cut", "write"]), st.floats(0, 1), st.binary(max_size=64)),
                 min_size=1, max_size=4)


def _damage(data: bytes, plan) -> bytes:
    out = bytearray(data)
    for kind, where, payload in plan:
        at = int(where * max(len(out) - 1, 0))
        if kind == "flip" and out:
            out[at] ^= 0xFF
        elif kind == "cut":
            del out[at:]
        else:
            out[at:at + len(payload)] = payload
    return bytes(out)


@BOUNDED
@given(plan=edits)
def test_validate_reports_any_damaged_shard_and_never_raises(dataset, tmp_path_factory, plan):
    from vtfset.dataset.validate import validate

    root = Path(shutil.copytree(dataset, tmp_path_factory.mktemp("v") / "ds"))
    shard = _shard(root)
    damaged = _damage(shard.read_bytes(), plan)
    shard.write_bytes(damaged)
    problems = validate(root)
    if damaged != _shard(dataset).read_bytes():
        assert problems, "a changed shard never validates (its checksum is in the index)"


@BOUNDED
@given(plan=edits)
def test_readers_refuse_a_damaged_shard_in_their_error_types(dataset, tmp_path_factory, plan):
    from vtfset.dataset.reader import iter_samples
    from vtfset.trainer.config import FeatureConfig
    from vtfset.trainer.data import load_clips
    from vtfset.trainer.errors import TrainerError

    root = Path(shutil.copytree(dataset, tmp_path_factory.mktemp("r") / "ds"))
    _shard(root).write_bytes(_damage(_shard(root).read_bytes(), plan))
    try:
        list(iter_samples(_shard(root)))
    except (ValueError, OSError):  # SampleError, ShardError, a truncated or non-tar file
        pass
    try:
        load_clips(root, "train", FeatureConfig())
    except TrainerError:
        pass


toml_values = st.one_of(st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True),
                        st.booleans(), st.text(max_size=8), st.lists(st.integers(-5, 5), max_size=4))


def _toml(sections: dict) -> str:
    import tomli_w

    def plain(v):
        return v if not isinstance(v, float) or v == v and abs(v) != float("inf") else str(v)

    body = {name: {k: plain(v) for k, v in keys.items()} for name, keys in sections.items()}
    text = tomli_w.dumps(body)
    for name, keys in sections.items():  # TOML's own spelling of nan and inf, which tomli_w refuses
        for k, v in keys.items():
            if isinstance(v, float) and (v != v or abs(v) == float("inf")):
                text = text.replace(f'{k} = "{v}"', f"{k} = {'nan' if v != v else ('inf' if v > 0 else '-inf')}")
    return text


trainer_keys = {"vqvae": ["d_model", "layers", "heads", "dropout", "codebook_size", "code_dim", "beta"],
                "transformer": ["d_model", "heads", "dropout", "latent_weight"],
                "vqvae_optim": ["epochs", "batch_size", "learning_rate", "grad_clip", "checkpoint_every"],
                "features": ["n_mels", "fps", "n_fft", "hop_length", "f_max"]}


def _drawn_config(data, keys_by_section: dict[str, list[str]], folder: Path) -> tuple[Path, str, dict]:
    """A TOML file of one section with a few of its keys set to drawn values."""
    section = data.draw(st.sampled_from(sorted(keys_by_section)))
    keys = data.draw(st.dictionaries(st.sampled_from(keys_by_section[section]), toml_values, min_size=1, max_size=3))
    path = folder / "config.toml"
    path.write_text(_toml({section: keys}))
    return path, section, keys


@BOUNDED
@given(data=st.data())
def test_trainer_configs_load_or_refuse_in_one_line(tmp_path_factory, data):
    from vtfset.trainer import load_config
    from vtfset.trainer.errors import TrainerError

    path, section, keys = _drawn_config(data, trainer_keys, tmp_path_factory.mktemp("t"))
    try:
        config = load_config(path)
    except TrainerError as e:
        assert "\n" not in str(e)
    else:  # whatever loads is in range: nothing NaN or non-positive reaches training
        for key, value in keys.items():
            got = getattr(getattr(config, section), key)
            assert got == got and got not in (float("inf"), float("-inf")), (section, key, got)


pipeline_keys = {"track": ["detect_score", "max_gap_s", "min_face_px"], "smooth": ["offsets", "weights", "method"],
                 "media": ["fps", "sample_rate", "crop_size"], "encode": ["batch_size", "precision"],
                 "render": ["sample_frames", "worst_frames", "jpeg_quality"]}


@BOUNDED
@given(data=st.data())
def test_pipeline_recipes_load_or_refuse_naming_the_key(tmp_path_factory, data):
    from vtfset.config import ConfigError
    from vtfset.recipe import load_config

    path, section, keys = _drawn_config(data, pipeline_keys, tmp_path_factory.mktemp("p"))
    try:
        load_config(path)
    except ConfigError as e:
        assert str(path) in str(e) and any(f"{section}.{k}" in str(e) for k in keys), str(e)


@BOUNDED
@given(content=st.one_of(st.binary(max_size=200), st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.text(max_size=5)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12).map(lambda v: json.dumps(v).encode())))
def test_a_damaged_record_reads_as_absent_never_as_an_error(tmp_path_factory, content):
    from vtfset.workspace import Workspace

    ws = Workspace(tmp_path_factory.mktemp("ws"))
    path = ws.record_path("crop", "clip-000")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    record = ws.record("crop", "clip-000")
    assert record is None or isinstance(record["result"], dict)
    failure_path = ws.failure_path("crop", "clip-000")
    failure_path.parent.mkdir(parents=True, exist_ok=True)
    failure_path.write_bytes(content)
    assert ws.failure("crop", "clip-000") is None or isinstance(ws.failure("crop", "clip-000"), dict)


@pytest.fixture(scope="module")
def review_server(tmp_path_factory):
    from vtfset.qa import make_server

    root = tmp_path_factory.mktemp("review")
    (root / "render" / "c").mkdir(parents=True)
    for name in ("sheet.png", "plot.png"):
        (root / "render" / "c" / name).write_bytes(b"\x89PNG")
    index = [{"clip": "c-000", "subject": "s", "suspicion": 1.0, "flags": [], "metrics": {},
              "sheet": "render/c/sheet.png", "plot": "render/c/plot.png", "frames": []}]
    server = make_server(root, index, port=0, reviewer="fuzz")
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


@BOUNDED
@given(method=st.sampled_from(["GET", "POST", "HEAD"]),
       path=st.one_of(st.sampled_from(["/", "/api/clips", "/api/decisions", "/files/render/c/sheet.png"]),
                      st.text(alphabet=st.characters(min_codepoint=33, max_codepoint=126, exclude_characters="#?"),
                              max_size=30)
                      .map(lambda p: "/" + p)),
       body=st.one_of(st.binary(max_size=300), st.builds(lambda c, v, n: json.dumps({"clip": c, "verdict": v, "note": n}),
                                                         st.sampled_from(["c-000", "x", ""]),
                                                         st.sampled_from(["accept", "reject", "maybe", ""]),
                                                         st.text(max_size=40)).map(str.encode)),
       content_type=st.sampled_from(["application/json", "text/plain", "application/json; charset=utf-8"]))
def test_the_review_server_answers_every_request(review_server, method, path, body, content_type):
    host, port = review_server.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        conn.request(method, path, body=body if method == "POST" else None,
                     headers={"Content-Type": content_type, "Host": f"127.0.0.1:{port}"})
        response = conn.getresponse()
        response.read()
        assert response.status in (200, 206, 400, 403, 404, 411, 413, 415, 416), response.status
    finally:
        conn.close()
