"""The DECA-compatible encoder contract (docs/encoder.md), the check that a model meets it, and the
onnxruntime wrapper the encode stage runs.

Input `image`: float32 N x 3 x 224 x 224, RGB in [0, 1], dynamic N. Named outputs `shape` 100,
`tex` 50, `exp` 50, `pose` 6, `cam` 3, `light` 27, `detail` 128. A model in DECA's packed layout —
one N x 236 output (shape, tex, exp, pose, cam, light in that order) and one N x 128 — is accepted
through an adapter that slices the packed output.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vtfset.lazy import lazy_module

ort = lazy_module("onnxruntime")

INPUT_NAME = "image"
INPUT_SIZE = 224
OUTPUTS: dict[str, int] = {"shape": 100, "tex": 50, "exp": 50, "pose": 6, "cam": 3, "light": 27, "detail": 128}
PACKED_ORDER = ("shape", "tex", "exp", "pose", "cam", "light")
PACKED_WIDTH = sum(OUTPUTS[k] for k in PACKED_ORDER)  # 236, DECA's E_flame output
# What one checked inference may take beyond the loaded model: DECA's two ResNet-50s need a few
# hundred MB for a batch of 8 crops; 4 GiB refuses a graph that would take the machine down.
CHECK_MEMORY_MB = 4096
# No coefficient of a working encoder is near this (FLAME's and the stand-in's are units to tens;
# DECA's camera scale about 10): a value past it, like NaN or Inf, is a broken model, and a clip
# coded with it is refused rather than shipped.
MAX_ABS_VALUE = 1e3


def first_implausible(values: dict[str, np.ndarray]) -> tuple[str, int, float] | None:
    """(output, frame, value) of the first non-finite or implausibly large value, or None."""
    for name, v in values.items():
        bad = ~(np.isfinite(v) & (np.abs(v) <= MAX_ABS_VALUE)).all(axis=1)
        if bad.any():
            frame = int(np.flatnonzero(bad)[0])
            row = v[frame]
            return name, frame, float(row[~(np.isfinite(row) & (np.abs(row) <= MAX_ABS_VALUE))][0])
    return None


class ContractError(ValueError):
    """A model that misses the contract; `report` says how."""

    def __init__(self, path: str, report: "ContractReport"):
        self.report = report
        super().__init__(f"{path}: does not meet the encoder contract\n" + report.text())


@dataclass
class ContractReport:
    path: str
    layout: str = ""  # "named", "packed" or "" when neither
    problems: list[str] = field(default_factory=list)
    dynamic_batch: bool = False
    inputs: dict[str, list] = field(default_factory=dict)
    outputs: dict[str, list] = field(default_factory=dict)
    batch_ms: float | None = None  # one batch of `timed_batch` frames, when timed
    timed_batch: int = 0
    peak_mb: float | None = None  # the bounded inference's peak resident memory, model included
    memory_limit_mb: int | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        lines = [f"model: {self.path}",
                 f"inputs: {', '.join(f'{k} {v}' for k, v in self.inputs.items())}",
                 f"outputs: {', '.join(f'{k} {v}' for k, v in self.outputs.items())}"]
        if self.ok:
            lines.append(f"contract: met ({self.layout} layout)")
        else:
            lines.append("contract: NOT met")
            lines += [f"  - {p}" for p in self.problems]
        lines.append(f"dynamic batch: {'yes' if self.dynamic_batch else 'no'}")
        if self.peak_mb is not None:
            lines.append(f"memory: {self.peak_mb:.0f} MB peak for a batch of {self.timed_batch}, model included "
                         f"(checked under a limit of {self.memory_limit_mb} MB beyond the loaded model)")
        if self.batch_ms is not None:
            lines.append(f"timing: {self.batch_ms:.1f} ms for a batch of {self.timed_batch} "
                         f"({1000 * self.timed_batch / self.batch_ms:.1f} frames/s)")
        return "\n".join(lines)


def _dims(shape: list) -> list:
    return [d if isinstance(d, int) else str(d) for d in shape]


def _check_tensor(problems: list[str], kind: str, name: str, found: list, width: int) -> None:
    expected = ["N", width]
    if len(found) != 2 or (isinstance(found[1], int) and found[1] != width):
        problems.append(f"{kind} {name!r}: shape {found}, expected {expected}")


def inspect(session: ort.InferenceSession, path: str) -> ContractReport:
    report = ContractReport(path)
    report.inputs = {i.name: _dims(i.shape) for i in session.get_inputs()}
    report.outputs = {o.name: _dims(o.shape) for o in session.get_outputs()}
    inputs = session.get_inputs()
    if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
        report.problems.append(f"inputs {list(report.inputs)}: expected exactly one input named {INPUT_NAME!r}")
    else:
        found = report.inputs[INPUT_NAME]
        want = ["N", 3, INPUT_SIZE, INPUT_SIZE]
        if len(found) != 4 or any(isinstance(f, int) and f != w for f, w in zip(found[1:], want[1:])):
            report.problems.append(f"input {INPUT_NAME!r}: shape {found}, expected {want}")
        if inputs[0].type != "tensor(float)":
            report.problems.append(f"input {INPUT_NAME!r}: type {inputs[0].type}, expected tensor(float)")
        report.dynamic_batch = bool(found) and not isinstance(found[0], int)
    outputs = report.outputs
    widths = {name: (shape[1] if len(shape) == 2 else None) for name, shape in outputs.items()}
    packed = [n for n, w in widths.items() if w == PACKED_WIDTH]
    if len(outputs) == 2 and packed and OUTPUTS["detail"] in widths.values():
        report.layout = "packed"
    elif set(OUTPUTS) & set(outputs):
        report.layout = "named"
        for name, width in OUTPUTS.items():
            if name not in outputs:
                report.problems.append(f"output {name!r}: missing, expected [N, {width}]")
            else:
                _check_tensor(report.problems, "output", name, outputs[name], width)
    else:
        report.problems.append(
            f"outputs {dict(outputs)}: expected named outputs {', '.join(f'{k} [N, {v}]' for k, v in OUTPUTS.items())}"
            f", or DECA's packed layout: one [N, {PACKED_WIDTH}] and one [N, {OUTPUTS['detail']}] output")
    if not report.dynamic_batch and INPUT_NAME in report.inputs:
        report.problems.append(f"input {INPUT_NAME!r}: batch dimension is fixed at {report.inputs[INPUT_NAME][0]}, "
                               "expected a dynamic N")
    return report


def providers() -> list[str]:
    """GPU providers first when this onnxruntime build has them, CPU always last."""
    have = ort.get_available_providers()
    order = [p for p in ("TensorrtExecutionProvider", "CUDAExecutionProvider") if p in have]
    return order + ["CPUExecutionProvider"]


def half_precision(path: str | Path) -> bytes:
    """The ONNX model at `path` with its float32 tensors in float16, as serialised bytes; its inputs
    and outputs stay float32 so callers see the same contract. onnxruntime's own converter, which
    keeps float32 where an op's precision needs it (its default block list)."""
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    return convert_float_to_float16(onnx.load(str(path)), keep_io_types=True).SerializeToString()


def session_options(threads: int) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


class Encoder:
    """A contract-checked onnxruntime session returning the named outputs for a batch of crops."""

    def __init__(self, session: ort.InferenceSession, path: str):
        self.session, self.path = session, path
        self.report = inspect(session, path)
        if not self.report.ok:
            raise ContractError(path, self.report)
        shapes = self.report.outputs
        self._names = (list(OUTPUTS) if self.report.layout == "named"
                       else sorted(shapes, key=lambda n: shapes[n][1] != PACKED_WIDTH))  # packed first

    @classmethod
    def load(cls, path: str | Path, threads: int = 1, provider_list: list[str] | None = None,
             half: bool = False) -> "Encoder":
        """`half`: run the model's float weights and activations in float16 (converted here, in
        memory; inputs and outputs stay float32), as a GPU's tensor cores want them."""
        model = half_precision(path) if half else str(path)
        session = ort.InferenceSession(model, session_options(threads), providers=provider_list or providers())
        return cls(session, str(path))

    def __call__(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """images: float32 N x 3 x 224 x 224 in [0, 1]. Raises ContractError when what the model
        returns is not what it declares (a graph whose real output width differs)."""
        values = self.session.run(self._names, {INPUT_NAME: np.ascontiguousarray(images, dtype=np.float32)})
        n = len(images)
        expected = ({name: OUTPUTS[name] for name in self._names} if self.report.layout == "named"
                    else dict(zip(self._names, (PACKED_WIDTH, OUTPUTS["detail"]))))
        wrong = [f"output {name!r}: returned {list(np.shape(value))}, expected [{n}, {expected[name]}]"
                 for name, value in zip(self._names, values) if np.shape(value) != (n, expected[name])]
        if wrong:
            raise ContractError(self.path, ContractReport(self.path, self.report.layout, wrong, self.report.dynamic_batch,
                                                          self.report.inputs, self.report.outputs))
        if self.report.layout == "named":
            return dict(zip(self._names, values))
        packed, detail = values
        out, start = {}, 0
        for name in PACKED_ORDER:
            out[name] = packed[:, start:start + OUTPUTS[name]]
            start += OUTPUTS[name]
        out["detail"] = detail
        return out

    def try_once(self, batch: int = 2) -> None:
        """One inference on a tiny random batch: a model whose declared outputs are not what it
        returns, or that cannot run at all (an allocation it cannot make), raises ContractError
        here rather than in the middle of a run."""
        images = np.random.default_rng(0).random((batch, 3, INPUT_SIZE, INPUT_SIZE), dtype=np.float32)
        try:
            self(images)
        except ContractError:
            raise
        except Exception as e:  # noqa: BLE001 - onnxruntime raises several unrelated types
            problem = f"onnxruntime could not run it on {batch} frames: {str(e).splitlines()[0][:300]}"
            raise ContractError(self.path, ContractReport(self.path, self.report.layout, [problem],
                                                          self.report.dynamic_batch, self.report.inputs,
                                                          self.report.outputs)) from None


def check_model(path: str | Path, batch: int = 8, threads: int = 1,
                memory_mb: int = CHECK_MEMORY_MB) -> ContractReport:
    """Load a model, compare it with the contract, run it on a tiny batch and on `batch` frames in a
    child process whose memory may grow by at most `memory_mb` past the loaded model, and time one
    batch here when all that passed."""
    path = str(path)
    try:
        session = ort.InferenceSession(path, session_options(threads), providers=providers())
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several unrelated types for bad files
        report = ContractReport(path)
        report.problems.append(f"onnxruntime cannot load it: {e}")
        return report
    report = inspect(session, path)
    if not report.ok:
        return report
    # A graph may allocate without bound at run time (a shape computed from the input): run it
    # first where an allocation past the limit fails that process, not this one or the machine.
    problems, peak = _run_bounded(path, batch, memory_mb)
    report.memory_limit_mb = memory_mb
    if problems:
        report.problems.extend(problems)
        return report
    encoder = Encoder(session, path)
    images = np.random.default_rng(0).random((batch, 3, INPUT_SIZE, INPUT_SIZE), dtype=np.float32)
    try:
        wild = first_implausible(encoder(images))  # also the warm-up: the first run allocates
        if wild is not None:
            name, frame, value = wild
            report.problems.append(f"on {batch} test frames it gives {name} = {value!r} (frame {frame}): expected "
                                   f"finite values within +-{MAX_ABS_VALUE:g} (the encode stage refuses such clips)")
            return report
        t0 = time.perf_counter()
        encoder(images)
    except ContractError as e:
        report.problems.extend(e.report.problems)
        return report
    except Exception as e:  # noqa: BLE001 - e.g. a GPU provider failing where the CPU child did not
        report.problems.append(f"onnxruntime could not run it on {batch} frames: {str(e).splitlines()[0][:300]}")
        return report
    report.batch_ms, report.timed_batch, report.peak_mb = 1000 * (time.perf_counter() - t0), batch, peak
    return report


def _run_bounded(path: str, batch: int, memory_mb: int) -> tuple[list[str], float | None]:
    """The problems of running the model (2 frames, then `batch`) in a child process under an
    address-space limit, and the child's peak resident memory in MB."""
    child = "import sys; from vtfset.encoder.contract import _bounded_child; _bounded_child(*sys.argv[1:])"
    proc = subprocess.run([sys.executable, "-c", child, path, str(batch), str(memory_mb)],
                          capture_output=True, text=True)
    for line in reversed(proc.stdout.strip().splitlines()):  # the answer, whatever else was printed
        try:
            answer = json.loads(line)
        except ValueError:
            continue
        if isinstance(answer, dict) and "problems" in answer:
            return answer["problems"], answer["peak_mb"]
    how = f"was killed by signal {-proc.returncode}" if proc.returncode < 0 else f"exited with {proc.returncode}"
    last = (proc.stderr.strip().splitlines() or ["no message"])[-1][:300]
    return [f"running it on {batch} frames in a checking process {how} (its memory limit: {memory_mb} MB beyond "
            f"the loaded model): {last}"], None


def _bounded_child(path: str, batch: str, memory_mb: str) -> None:
    import os
    import resource

    # CPU only: the limit bounds host memory, and a GPU provider reserves address space of its own
    # (and may hold an exclusive GPU the parent already has); the parent's run covers the GPU.
    encoder = Encoder.load(path, threads=1, provider_list=["CPUExecutionProvider"])
    loaded = _address_space_bytes()
    if loaded is not None:
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        limit = loaded + int(memory_mb) * 2**20
        resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY else min(limit, hard), hard))
    problems: list[str] = []
    try:
        for frames in (2, int(batch)):  # a tiny batch first: its outputs' real shapes
            encoder(np.random.default_rng(0).random((frames, 3, INPUT_SIZE, INPUT_SIZE), dtype=np.float32))
    except ContractError as e:
        problems = e.report.problems
    except Exception as e:  # noqa: BLE001 - onnxruntime raises several unrelated types
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, MemoryError) or "Failed to allocate memory" in text:
            problems = [f"running it on {batch} frames needs more than the limit of {memory_mb} MB beyond the "
                        "loaded model (an allocation failed); raise --memory-mb if this model really needs it"]
        else:
            problems = [f"onnxruntime could not run it on {batch} frames: {text[:300]}"]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(json.dumps({"problems": problems, "peak_mb": peak_mb}), flush=True)
    os._exit(0)  # the answer is out: no teardown of onnxruntime under the limit can change it


def _address_space_bytes() -> int | None:
    """This process's virtual size (Linux), the base an address-space limit adds to."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
