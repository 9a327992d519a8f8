"""One shard sample: how its members are encoded and decoded (docs/data-format.md); what they are
is `schema.SAMPLE`.

A sample is a clip: `<key>.json` (metadata), `<key>.flac` (or `.wav`, 16 kHz mono), `<key>.npz`
(per-frame arrays) and optionally `<key>.mp4` (the 512 crops). Every encoder here is byte-
reproducible: the same inputs give the same bytes, on any machine with the same library versions
(FLAC through FFmpeg's bit-exact mode, npz written entry by entry in name order with a fixed date).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import wave
import zipfile
from collections.abc import Collection, Mapping
from pathlib import Path

import numpy as np

from ..lazy import lazy_module
from vtfset import __version__

from .config import SampleConfig
from .schema import DECLARED, FRAMES, KEY_PATTERN, MAX_KEY_LENGTH, SAMPLE, SAMPLE_RATE, SampleSpec

av = lazy_module("av")

# PCM scale shared with vtfset.media.audio (write_wav / read_wav), so a clip's float samples read
# from its audio.wav and from its shard are the same numbers.
_PCM_SCALE = 32767.0
# zip's earliest representable date; every npz entry carries it instead of the time of writing.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class SampleError(ValueError):
    """A sample that cannot be built or decoded; the message names the key and what was expected."""


def check_key(key: str) -> str:
    if not isinstance(key, str) or not KEY_PATTERN.match(key) or len(key) > MAX_KEY_LENGTH:
        raise SampleError(f"sample key {key!r}: expected 1-{MAX_KEY_LENGTH} letters, digits, '_' or '-', "
                          "starting with a letter or digit (no dots)")
    return key


def expected_audio_samples(frames: int, fps: float, sample_rate: int = SAMPLE_RATE) -> int:
    return round(frames * sample_rate / fps)


# --- audio -----------------------------------------------------------------------------------------

def to_pcm16(samples: np.ndarray) -> np.ndarray:
    """Float samples in [-1, 1] to 16-bit PCM, rounding as vtfset.media.audio.write_wav does."""
    x = np.asarray(samples)
    if x.dtype == np.int16:
        return x
    # The same arithmetic as write_wav (in the samples' own precision), so the same floats give the same PCM.
    return np.clip(np.round(x * _PCM_SCALE), -32768, 32767).astype(np.int16)


def from_pcm16(pcm: np.ndarray) -> np.ndarray:
    return np.maximum(pcm.astype(np.float32) / np.float32(_PCM_SCALE), np.float32(-1.0))


def read_wav_pcm(path: str | Path) -> tuple[np.ndarray, int]:
    """A 16-bit PCM mono WAV's samples, as int16, and its rate (the crop stage's audio.wav)."""
    with wave.open(str(path), "rb") as w:
        if w.getnchannels() != 1 or w.getsampwidth() != 2:
            raise SampleError(f"{path}: expected 16-bit PCM mono, got {w.getnchannels()} channel(s) of "
                              f"{8 * w.getsampwidth()} bits")
        return np.frombuffer(w.readframes(w.getnframes()), dtype="<i2").astype(np.int16), w.getframerate()


def encode_wav(samples: np.ndarray, rate: int) -> bytes:
    buffer = io.BytesIO()
    with wave.open(buffer, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(to_pcm16(samples).astype("<i2").tobytes())
    return buffer.getvalue()


def encode_flac(samples: np.ndarray, rate: int) -> bytes:
    """16-bit mono FLAC. FFmpeg's bit-exact flags keep its version string out of the stream (the
    vendor string reads just "ffmpeg"); the muxer's 8 KiB padding block is removed afterwards."""
    pcm = to_pcm16(samples)
    buffer = io.BytesIO()
    with av.open(buffer, "w", format="flac") as container:
        container.flags = container.flags | av.container.Flags.bitexact.value
        stream = container.add_stream("flac", rate=rate, layout="mono")
        stream.format = "s16"
        stream.codec_context.flags = stream.codec_context.flags | av.codec.context.Flags.bitexact.value
        if len(pcm):
            frame = av.AudioFrame.from_ndarray(pcm[None, :], format="s16", layout="mono")
            frame.sample_rate, frame.pts = rate, 0
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return _strip_flac_padding(buffer.getvalue())


def _strip_flac_padding(data: bytes) -> bytes:
    """Drop PADDING metadata blocks (type 1), marking the new last block (FLAC format, section
    METADATA_BLOCK_HEADER: 1 bit last-block flag, 7 bits type, 24 bits length)."""
    if data[:4] != b"fLaC":
        raise SampleError("the FLAC encoder wrote no fLaC marker")
    blocks, pos, last = [], 4, False
    while not last:
        header = data[pos]
        last, kind = bool(header & 0x80), header & 0x7F
        length = int.from_bytes(data[pos + 1:pos + 4], "big")
        blocks.append((kind, data[pos + 4:pos + 4 + length]))
        pos += 4 + length
    kept = [(kind, body) for kind, body in blocks if kind != 1]
    out = bytearray(b"fLaC")
    for i, (kind, body) in enumerate(kept):
        out.append(kind | (0x80 if i == len(kept) - 1 else 0))
        out += len(body).to_bytes(3, "big") + body
    return bytes(out) + data[pos:]


def decode_audio(data: bytes, extension: str) -> tuple[np.ndarray, int]:
    """Mono float32 samples in [-1, 1] and the sample rate of a `.flac` or `.wav` member."""
    if extension == "wav":
        with wave.open(io.BytesIO(data), "rb") as w:
            if w.getnchannels() != 1 or w.getsampwidth() != 2:
                raise SampleError(f"wav: expected 16-bit PCM mono, got {w.getnchannels()} channel(s) of "
                                  f"{8 * w.getsampwidth()} bits")
            return from_pcm16(np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")), w.getframerate()
    if extension != "flac":
        raise SampleError(f"audio member .{extension}: expected one of {SAMPLE.member('audio').extensions}")
    depth = _flac_bits_per_sample(data)
    if depth is not None and depth != 16:  # FFmpeg would widen it to int16; the format is 16-bit
        raise SampleError(f"flac: expected 16-bit samples, the stream has {depth}-bit")
    chunks, rate = [], None
    try:
        with av.open(io.BytesIO(data), format="flac") as container:
            stream = container.streams.audio[0]
            if stream.channels != 1:
                raise SampleError(f"flac: expected mono, got {stream.channels} channels")
            rate = stream.sample_rate
            for frame in container.decode(stream):
                # One plane of mono samples: read as a view (to_ndarray's copy and stacking of
                # each small FLAC frame was half the decode's time).
                chunks.append(np.frombuffer(frame.planes[0], dtype=np.int16, count=frame.samples)
                              if frame.format.name in ("s16", "s16p") else frame.to_ndarray().reshape(-1))
    except av.error.FFmpegError as e:
        raise SampleError(f"flac: cannot decode ({e})") from None
    pcm = np.concatenate(chunks) if chunks else np.zeros(0, np.int16)
    if pcm.dtype != np.int16:
        raise SampleError(f"flac: expected 16-bit samples, decoded {pcm.dtype}")
    signature = _flac_md5(data)
    # FFmpeg decodes past a damaged frame (a flipped byte) with a warning; the MD5 of the whole
    # decoded signal that FLAC keeps in its header is what tells the audio changed.
    if signature is not None and hashlib.md5(pcm.astype("<i2").tobytes()).digest() != signature:
        raise SampleError("flac: the decoded audio differs from the MD5 signature in the stream's own header "
                          "(STREAMINFO): the audio was damaged after it was written")
    return from_pcm16(pcm), rate


def _has_streaminfo(data: bytes) -> bool:
    return data[:4] == b"fLaC" and len(data) >= 42 and data[4] & 0x7F == 0 and int.from_bytes(data[5:8], "big") == 34


def _flac_bits_per_sample(data: bytes) -> int | None:
    """STREAMINFO's bits per sample (5 bits, stored minus one, after 20 bits of rate and 3 of channels)."""
    if not _has_streaminfo(data):
        return None
    packed = int.from_bytes(data[8 + 10:8 + 18], "big")  # rate 20, channels-1 3, bits-1 5, samples 36
    return ((packed >> 36) & 0x1F) + 1


def _flac_md5(data: bytes) -> bytes | None:
    """The MD5 of the unencoded audio that a FLAC stream's STREAMINFO block carries (its last 16 of
    34 bytes; FLAC format, section METADATA_BLOCK_STREAMINFO), or None when absent or all zero."""
    if not _has_streaminfo(data):
        return None
    signature = data[8 + 18:8 + 34]
    return None if signature == bytes(16) else signature


# --- arrays ----------------------------------------------------------------------------------------

def encode_npz(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An uncompressed npz that np.load reads, with entries in name order and a fixed date, so the
    same arrays always give the same bytes. (np.savez happens to be reproducible too, through
    zipfile's default entry date, but in keyword order and with zip64 fields; writing the archive
    here makes every byte a choice of this format.)"""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for name in sorted(arrays):
            entry = io.BytesIO()
            value = np.ascontiguousarray(arrays[name])
            value = value.astype(value.dtype.newbyteorder("<"), copy=False)  # the format is little-endian
            np.lib.format.write_array(entry, value, allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.create_system = 3  # unix, whatever the writing machine
            info.external_attr = 0o644 << 16
            info.compress_type = zipfile.ZIP_STORED
            archive.writestr(info, entry.getvalue())
    return buffer.getvalue()


# What one sample's npz may hold. A 30-minute clip's arrays are about 60 MB; these bound what a
# damaged or hostile member can make a reader allocate (a 1.6 MB zip bomb took validate to 2 GB,
# a header declaring a huge shape was a MemoryError): checked before anything is decompressed.
MAX_NPZ_ARRAY_BYTES = 512 * 2**20
MAX_NPZ_BYTES = 1024 * 2**20


def decode_npz(data: bytes, names: Collection[str] | None = None) -> dict[str, np.ndarray]:
    """A sample's arrays (only those in `names`, when given: a reader that needs three of a
    sample's dozen skips parsing the rest), each member's size and its .npy header's declared shape
    checked against the limits above before its bytes are read (so neither a zip bomb nor a forged
    shape is allocated). Raises ValueError (or zipfile.BadZipFile) naming the member."""
    arrays, total = {}, 0
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        for info in archive.infolist():
            name = info.filename
            if not name.endswith(".npy"):
                raise ValueError(f"npz member {name!r}: expected only .npy members")
            if info.file_size > MAX_NPZ_ARRAY_BYTES or total + info.file_size > MAX_NPZ_BYTES:
                raise ValueError(f"npz member {name!r}: {info.file_size} bytes uncompressed, over the limit of "
                                 f"{MAX_NPZ_ARRAY_BYTES} per array and {MAX_NPZ_BYTES} per sample")
            total += info.file_size
            if names is not None and name[:-4] not in names:
                continue
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                               (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                if read_header is None:
                    raise ValueError(f"npz member {name!r}: unsupported .npy version {version}")
                shape, fortran, dtype = read_header(member)
                if dtype.hasobject:
                    raise ValueError(f"npz member {name!r}: object arrays are not allowed")
                declared = math.prod(shape) * dtype.itemsize
                if declared > info.file_size:  # the header claims more than the member holds
                    raise ValueError(f"npz member {name!r}: its header declares {shape} {dtype} "
                                     f"({declared} bytes) in a {info.file_size}-byte member")
                raw = member.read(declared)
            if len(raw) != declared:
                raise ValueError(f"npz member {name!r}: {len(raw)} bytes of data, its header declares {declared}")
            array = np.frombuffer(raw, dtype=dtype)
            arrays[name[:-4]] = (array.reshape(shape[::-1]).T if fortran else array.reshape(shape)).copy()
    return arrays


def encode_json(obj: Mapping) -> bytes:
    return (json.dumps(obj, sort_keys=True, ensure_ascii=False, allow_nan=False, indent=1, default=_plain)
            + "\n").encode("utf-8")


def _plain(value):
    """NumPy scalars and arrays in metadata (a record's figures often are) as JSON numbers and lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return value.as_posix()
    raise TypeError(f"metadata value {value!r} of type {type(value).__name__} is not JSON")


# --- building one sample ---------------------------------------------------------------------------

_AUDIO_ENCODERS = {"flac": encode_flac, "wav": encode_wav}


def build_sample(meta: Mapping, audio: str | Path | tuple[np.ndarray, int], arrays: Mapping[str, np.ndarray],
                 mp4: bytes | None = None, config: SampleConfig = SampleConfig(),
                 declared: Mapping[str, tuple[np.ndarray, dict]] | None = None,
                 spec: SampleSpec = SAMPLE) -> dict[str, bytes]:
    """The members {extension: bytes} of one clip's sample, checked against the spec.

    meta: the provenance fields of docs/data-format.md (key, video_id, clip_id, subject, split,
      start_s, end_s, source, pack, fingerprints, qa, coefficients, and any extra fields); `fps`
      defaults to 30, `sample_rate` to 16000, `vtfset_version` to this package's; `frames` and
      `audio_samples` are filled in from the arrays and checked against any given.
    audio: the clip's 16-bit PCM mono WAV (the crop stage's audio.wav) or (samples, rate).
    arrays: the spec's npz arrays by name (the seven coefficients, their `raw_` twins unless the
      coefficients are the truth, the identity, crop transforms, landmarks), cast to the spec's
      dtypes; all but `time`, which is made here from fps.
    declared: further per-frame arrays a stage declares it ships, {name: (array, {"dtype",
      "shape" (the trailing dims), "stage"})}; listed in the json's "arrays" so readers and the
      validator know them without the pipeline.
    """
    meta = dict(meta)
    key = check_key(meta.get("key", ""))
    meta.setdefault("fps", 30.0)
    meta.setdefault("sample_rate", SAMPLE_RATE)
    meta.setdefault("vtfset_version", __version__)
    if "time" in arrays:
        raise SampleError(f"{key}: time is i / fps; build_sample writes it")
    unknown = sorted(set(arrays) - {a.name for a in spec.arrays})
    if unknown:
        raise SampleError(f"{key}: arrays {unknown} are not in the sample's spec (a stage's own arrays are `declared`)")
    per_frame = [a.name for a in spec.arrays if a.shape[:1] == (FRAMES,) and a.name in arrays]
    n = len(arrays[per_frame[0]]) if per_frame else 0
    if isinstance(audio, tuple):
        pcm, audio_rate = to_pcm16(audio[0]), int(audio[1])
    else:
        pcm, audio_rate = read_wav_pcm(audio)
    listed = {name: {"dtype": entry.get("dtype"), "shape": list(entry.get("shape", ())), "stage": entry.get("stage")}
              for name, (_, entry) in sorted((declared or {}).items())}
    if listed:
        meta[DECLARED] = listed
    problems = [message for _, message in spec.field_problems({"frames": n, "audio_samples": len(pcm), **meta})]
    if problems:
        raise SampleError(f"{key}: {'; '.join(problems)}")
    fps, rate = float(meta["fps"]), meta["sample_rate"]
    if audio_rate != rate:
        raise SampleError(f"{key}: audio at {audio_rate} Hz, expected {rate}")
    expected_samples = expected_audio_samples(n, fps, rate)
    if abs(len(pcm) - expected_samples) > config.audio_tolerance:
        raise SampleError(f"{key}: {len(pcm)} audio samples for {n} frames at {fps:g} fps, expected "
                          f"{expected_samples} (+-{config.audio_tolerance})")
    for field_name, value in (("frames", n), ("audio_samples", len(pcm))):
        if field_name in meta and meta[field_name] != value:
            raise SampleError(f"{key}: meta says {field_name} {meta[field_name]}, the data holds {value}")
        meta[field_name] = value

    given = {**arrays, "time": np.arange(n, dtype=np.float64) / fps}
    expected = [(a, a.required(meta["coefficients"])) for a in spec.arrays]
    for name, entry in listed.items():
        try:
            expected.append((spec.declared(name, entry), True))
        except ValueError as e:
            raise SampleError(f"{key}: {e}") from None
        given[name] = declared[name][0]
    out: dict[str, np.ndarray] = {}
    for array, required in expected:
        if array.name not in given:
            if required:
                raise SampleError(f"{key}: array {array.name} is missing")
            continue
        value = np.asarray(given[array.name])
        if value.shape != array.shape_of(n):
            raise SampleError(f"{key}: {array.name} has shape {value.shape}, expected {array.shape_of(n)}")
        out[array.name] = value = value.astype(array.dtype, copy=False)
        if not np.all(np.isfinite(value)):
            row = int(np.flatnonzero(~np.isfinite(value.reshape(value.shape[0], -1)).all(axis=1))[0])
            raise SampleError(f"{key}: {array.name} has NaN or Inf (first at row {row})")

    if config.audio_format not in spec.member("audio").extensions:
        raise SampleError(f"audio_format {config.audio_format!r}, expected one of {spec.member('audio').extensions}")
    members = {"json": encode_json(meta), "npz": encode_npz(out),
               config.audio_format: _AUDIO_ENCODERS[config.audio_format](pcm, rate)}
    if mp4 is not None:
        members["mp4"] = bytes(mp4)
    return members


# --- reading one sample ----------------------------------------------------------------------------

def decode_sample(members: Mapping[str, bytes], key: str | None = None,
                  arrays: Collection[str] | None = None, spec: SampleSpec = SAMPLE) -> dict:
    """The reader's dict for one sample's raw members ({extension: bytes}, as tarfile or WebDataset
    gives them): "__key__", then each member of the spec present under its name: "json" parsed,
    "npz" its arrays (only `arrays`, when given), "audio" float32 samples beside "sample_rate",
    any other (the mp4) its bytes."""
    key = key if key is not None else members.get("__key__")
    problems = spec.member_problems(members)
    if problems:
        raise SampleError(f"{key}: {problems[0]}")
    sample: dict = {"__key__": key}
    for member in spec.members:
        extension = next((ext for ext in member.extensions if ext in members), None)
        if extension is None:
            continue
        data = members[extension]
        if member.name == "audio":
            try:
                sample["audio"], sample["sample_rate"] = decode_audio(data, extension)
            except SampleError as e:
                raise SampleError(f"{key}: {e}") from None
        elif member.name in ("json", "npz"):
            try:
                sample[member.name] = json.loads(data) if member.name == "json" else decode_npz(data, arrays)
            except (ValueError, zipfile.BadZipFile, OSError) as e:
                raise SampleError(f"{key}: cannot decode its json or npz ({e})") from None
        else:
            sample[member.name] = data
    return sample
