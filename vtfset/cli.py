"""The `vtfset` command line.

Exit codes: 0 done; 1 some items failed (their reasons are printed; `--allow-failures` makes that 0);
2 bad input or a refused run (the message names the file, key or row); 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import __version__
from .config import ConfigError, load_config
from .manifest import ManifestError, load_manifest
from .recipes import recipe_path
from .runner import Interrupted, RunRefused, StageRefused, cores, pipeline_status
from .runner.session import load_workspace, run_recipe
from .stages import dataset_root, finished, finished_outputs, recipe_stages, stage_names
from .stages.identity import clip_flags, far_clips
from .bench import KINDS as BENCH_KINDS
from .atomic import dumps
from .workspace import Workspace, WorkspaceError

EXIT_FAILED_ITEMS = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
MAX_WORKERS_PER_CORE = 4  # more processes than this only thrash; --workers above it is refused


class CliError(Exception):
    """A user error: printed as one message, exit code EXIT_BAD_INPUT."""


def _say(text: str = "") -> None:
    print(text, flush=True)


def _print_summary(ws: Workspace, stages: dict) -> None:
    _say(f"{'stage':<10}{'done':>7}{'failed':>8}{'pending':>9}{'blocked':>9}  outputs")
    for name, c in stages.items():
        if "refused" in c:
            _say(f"{name:<10}  refused: {c['refused']}")
            continue
        if c.get("not_run"):
            _say(f"{name:<10}  not run (another stage was refused)")
            continue
        _say(f"{name:<10}{c['done']:>7}{c['failed']:>8}{c['pending']:>9}{c['blocked']:>9}  {ws.stage_dir(name)}")
        for reason, n in c["failure_reasons"]:
            _say(f"{'':<10}  {n} failed: {reason}  (details: {ws.stage_dir(name) / '_failed'})")
        for reason, n in c.get("empty_reasons", []):
            _say(f"{'':<10}  {n} done with nothing to show: {reason}")


def _check_workers(workers: int | None) -> None:
    if workers is None:
        return
    limit = MAX_WORKERS_PER_CORE * cores()
    if not 0 <= workers <= limit:
        raise CliError(f"--workers {workers}: expected 0 (one per core) to {limit} "
                       f"({MAX_WORKERS_PER_CORE} x the {cores()} cores this process may use)")


def _check_ray(workers: int | None) -> None:
    """Before anything is read or written: Ray installed, and no local-pool option given with it."""
    from .runner.ray import RayMissing, require_ray

    try:
        require_ray()
    except RayMissing as e:
        raise CliError(str(e)) from None
    if workers is not None:
        raise CliError(f"--workers {workers} sizes the local process pool; under --executor ray the cluster's "
                       "CPUs and each stage's declared resources decide how many items run at once")


def execute(pipeline: Path, manifest: Path, workdir: Path, workers: int | None, until: str | None,
            claim: bool = True, executor: str = "local", address: str | None = None, pack: str | None = None) -> dict:
    if executor == "ray":
        _check_ray(workers)
    config = load_config(pipeline)
    if pack is not None:
        config = _with_pack(config, pack)
    stages = recipe_stages(config)  # refuses a stage list the registry cannot run, before any work
    videos = load_manifest(manifest)  # refuses before the workspace is touched
    names = [s.name for s in stages]
    if until is not None and until not in names:
        raise CliError(f"--until {until!r}: not a stage of this recipe, expected one of {', '.join(names)}")
    _check_workers(workers)
    ws = Workspace(workdir)
    try:
        summary = run_recipe(stages, config, videos, workdir, workers, until=until, claim=claim,
                             executor=executor, address=address,
                             sources={"pipeline_file": str(pipeline.resolve()), "manifest_file": str(manifest.resolve()),
                                      "pack": None if pack is None else config.encode.pack},
                             announce=lambda text: _say(f"vtfset {__version__}: {text} (from {manifest}, {pipeline})"))
    except RunRefused as e:
        _print_summary(ws, e.summary["stages"])
        raise
    _print_summary(ws, summary["stages"])
    return summary


def _failed(summary: dict) -> int:
    return sum(c.get("failed", 0) for c in summary["stages"].values())


def _with_pack(config, pack: str):
    """The recipe with `encode.pack` set from the command line: a folder relative to the current
    directory (as any path on a command line), or the bundled "standin"."""
    import dataclasses

    if pack != "standin":
        folder = Path(pack).expanduser().resolve()
        if not (folder / "pack.toml").is_file():
            raise CliError(f"--pack {pack}: {folder / 'pack.toml'}: no such file (a model pack folder, as "
                           "`vtfset models export-deca --out DIR` writes, or standin)")
        pack = str(folder)
    return dataclasses.replace(config, encode=dataclasses.replace(config.encode, pack=pack))


def _recorded_sources(args: argparse.Namespace) -> tuple[str, str, str | None]:
    """--pipeline, --manifest and --pack, each from the command line or, when left out, as the
    workspace recorded them at its last run."""
    if args.pipeline and args.manifest:
        return args.pipeline, args.manifest, args.pack
    snapshot = Workspace(args.workdir).load_snapshot()[0] if (Path(args.workdir) / "workspace.json").is_file() else {}
    pipeline = args.pipeline or snapshot.get("pipeline_file")
    manifest = args.manifest or snapshot.get("manifest_file")
    if not pipeline or not manifest:
        missing = " and ".join(f"--{k}" for k, v in (("pipeline", pipeline), ("manifest", manifest)) if not v)
        raise CliError(f"{args.workdir}: {missing} needed (a new workspace; an existing one reruns with the recipe "
                       "and manifest it recorded)")
    _say(f"rerunning {args.workdir} with its recorded recipe {pipeline} and manifest {manifest}"
         if not (args.pipeline or args.manifest) else f"{args.workdir}: recorded "
         f"{'manifest ' + manifest if not args.manifest else 'recipe ' + pipeline}")
    return pipeline, manifest, args.pack or snapshot.get("pack")


def cmd_run(args: argparse.Namespace) -> int:
    if args.address is not None and args.executor != "ray":
        raise CliError("--address names a Ray cluster; it needs --executor ray")
    pipeline, manifest, pack = _recorded_sources(args)
    summary = execute(Path(pipeline), Path(manifest), Path(args.workdir), args.workers, args.until,
                      executor=args.executor, address=args.address, pack=pack)
    _say(f"status: vtfset status {args.workdir}")
    failed = _failed(summary)
    if failed and not args.allow_failures:
        _say(f"{failed} item(s) failed (exit code {EXIT_FAILED_ITEMS}; --allow-failures when failures are expected)")
        return EXIT_FAILED_ITEMS
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    ws, config, videos, snapshot = load_workspace(args.workdir)
    stages = pipeline_status(recipe_stages(config), config, videos, ws, until=snapshot.get("until"), verify=args.verify)
    if args.json:
        print(dumps({"workspace": str(ws.root), "recipe": config.name, "videos": len(videos),
                     "stages": stages}, sort_keys=False, indent=2))
    else:
        _say(f"workspace {ws.root}: recipe {config.name!r}, {len(videos)} video(s)")
        _print_summary(ws, stages)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .synth.corpus import CorpusConfig, write_corpus

    workdir = Path(args.workdir)
    _check_workers(args.workers)
    Workspace(workdir).check_claimable()  # before the demo's input is written into it
    manifest = workdir / "input" / "manifest.csv"
    if manifest.is_file():
        _say(f"demo input: reusing {manifest.parent}")
    else:
        _say(f"demo input: writing a synthetic corpus (stand-in heads talking) to {manifest.parent}")
        write_corpus(manifest.parent, CorpusConfig(subjects=3, utterances=2, seconds=(2.5, 3.5)),
                     progress=lambda vid, seconds: _say(f"  {vid}: {seconds:.1f} s"))
    execute(recipe_path("demo"), manifest, workdir, args.workers, None, claim=False)
    datasets = finished_outputs(workdir, "stats", "table")
    if not datasets:
        raise CliError(f"{workdir}: the demo's pipeline did not finish its dataset; see vtfset status {workdir}")
    dataset = datasets[0].parent
    _say(f"\ndataset {dataset} (vtfset shards validate {workdir}):\n{datasets[0].read_text()}")
    _demo_trainer(workdir, dataset)
    _say(f"demo done. outputs: {workdir.resolve()}   status: vtfset status {workdir} --json\n"
         f"review the clips: vtfset qa serve {workdir}   (then open http://127.0.0.1:8765/)")
    return 0


DEMO_TRAIN_EPOCHS = 8  # a brief run: the demo shows the trainer working, docs/trainer.md measures it


def _demo_trainer(workdir: Path, dataset: Path) -> None:
    """Train the tiny model briefly on the demo's shards, evaluate it, animate one test utterance."""
    import dataclasses

    from .trainer import animate, evaluate, format_report, load_config, train

    tiny = load_config("tiny")
    config = dataclasses.replace(
        tiny, vqvae_optim=dataclasses.replace(tiny.vqvae_optim, epochs=DEMO_TRAIN_EPOCHS),
        transformer_optim=dataclasses.replace(tiny.transformer_optim, epochs=DEMO_TRAIN_EPOCHS))
    run = workdir / "train" / "tiny"
    _say(f"training the tiny VividTalker model for {DEMO_TRAIN_EPOCHS} + {DEMO_TRAIN_EPOCHS} epochs on {dataset}")
    lines: list[str] = []
    train(dataset, config, run, log=lines.append)
    _say(f"  {lines[-1] if lines else ''}\n  run: {run}")
    _say(format_report(evaluate(run, dataset, split="test")))
    (split,) = finished(workdir, "split").values()
    test_clip = next(s["members"][0] for s in split.result["splits"] if s["id"] == "test" and s["members"])
    audio = finished(workdir, "crop")[test_clip].path("audio")
    video, _ = animate(run, audio, workdir / "train" / f"animate-{test_clip}.mp4")
    _say(f"animated the test utterance {test_clip}: {video}")


def cmd_synth(args: argparse.Namespace) -> int:
    from .synth.corpus import CorpusConfig, write_corpus

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise CliError(f"--size {args.size!r}: expected WIDTHxHEIGHT, e.g. 640x360") from None
    if args.subjects < 1 or args.utterances < 1 or not 0 < args.seconds[0] <= args.seconds[1]:
        raise CliError("--subjects and --utterances must be at least 1 and --seconds MIN MAX positive, MIN <= MAX")
    config = CorpusConfig(subjects=args.subjects, utterances=args.utterances, fps=args.fps, size=(width, height),
                          seed=args.seed, seconds=tuple(args.seconds))
    ratios = dict(zip(("train", "val", "test"), args.split))
    if args.truth_shards:
        _check_truth_shards(Path(args.truth_shards), args.subjects, ratios, args.seed)
    started = time.perf_counter()
    try:
        manifest = write_corpus(args.out, config, progress=lambda vid, seconds: _say(f"{vid}: {seconds:.1f} s"))
    except ValueError as e:
        raise CliError(str(e)) from None
    _say(f"wrote {args.subjects * args.utterances} video(s) in {time.perf_counter() - started:.1f} s: "
          f"{manifest} (videos/, truth/ beside it)")
    if args.truth_shards:
        from .dataset.from_truth import write_truth_shards

        shards = write_truth_shards(args.out, args.truth_shards, ratios=ratios, seed=args.seed)
        counts = ", ".join(f"{split} {sum(s.split == split for s in shards)}" for split in ("train", "val", "test"))
        _say(f"truth shards (the corpus's own coefficients, no pipeline): {args.truth_shards} ({counts} shard(s))")
    return 0


def _check_truth_shards(folder: Path, subjects: int, ratios: dict[str, float], seed: int) -> None:
    """Before any video is rendered: the truth shards' folder is new or empty (stale shards of an
    older corpus would be read beside the new ones), and the subjects can fill every split."""
    from .dataset.split import SplitError, SubjectInfo, assign_splits

    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise CliError(f"--truth-shards {folder}: exists and is not an empty folder; choose a new one (its old "
                       "shards would be read beside the new)")
    try:
        assign_splits({f"s{i}": SubjectInfo(1, 1.0) for i in range(subjects)}, ratios, seed, "subjects")
    except SplitError as e:
        raise CliError(f"--truth-shards with --subjects {subjects}: {e} (or give --split TRAIN VAL TEST)") from None


def cmd_models_check(args: argparse.Namespace) -> int:
    from .encoder.contract import check_model

    if not Path(args.model).is_file():
        raise CliError(f"{args.model}: no such file")
    if args.batch < 1:
        raise CliError(f"--batch {args.batch}: expected at least 1 frame")
    report = check_model(args.model, batch=args.batch)
    _say(report.text())
    return 0 if report.ok else 1


def cmd_models_export_deca(args: argparse.Namespace) -> int:
    from .encoder.deca_export import DecaExportError, export_deca

    _say(f"exporting {args.checkpoint} and {args.flame} to a deca pack (two ResNet-50s: seconds to a minute)")
    try:
        report = export_deca(Path(args.checkpoint), Path(args.flame), Path(args.out))
    except DecaExportError as e:
        raise CliError(str(e)) from None
    differences = report["max_abs_difference"]
    _say(f"loaded E_flame, E_detail and D_detail strictly from {args.checkpoint}"
         + (f" (ignored entries: {', '.join(report['checkpoint']['ignored_entries'])})"
            if report["checkpoint"]["ignored_entries"] else ""))
    _say(f"validated the FLAME model {args.flame}")
    _say(f"ONNX Runtime vs torch, max abs difference: encoder {differences['encoder']:.2g}, "
         f"detail decoder {differences['detail_decoder']:.2g} (allowed {report['tolerance']:g})")
    for role, path in report["files"].items():
        _say(f"  {role}: {path}")
    _say(f"wrote the deca pack {report['out']} in {report['seconds']:.0f} s; use it with\n"
         f"  vtfset run --pipeline pipelines/vtfset.toml --manifest M --workdir W --pack {report['out']}\n"
         f"(or in a recipe: [encode] pack = \"{Path(report['out']).resolve()}\")")
    return 0


def cmd_models_train_standin(args: argparse.Namespace) -> int:
    from .encoder.standin_train import config_from_args, train_standin

    for name, value, least in (("--samples", args.samples, 1), ("--epochs", args.epochs, 1),
                               ("--refine-epochs", args.refine_epochs, 0)):
        if value is not None and value < least:
            raise CliError(f"{name} {value}: expected at least {least}")
    config = config_from_args(args.seed, args.samples, args.epochs, args.refine_epochs)
    _say(f"training the stand-in encoder: seed {config.seed}, {config.samples} renders, {config.epochs} + "
         f"{config.refine_epochs} epochs (the shipped recipe takes about an hour on 2 cores)")
    result = train_standin(config, out=Path(args.out) if args.out else None, log=_say)
    _say(f"done: {result.onnx_path} (rendering {result.seconds_rendering:.0f} s, training {result.seconds_training:.0f} s)")
    return 0


def cmd_models_quantize(args: argparse.Namespace) -> int:
    from .encoder.packs import resolve
    from .encoder.quantize import quantize_pack

    target = quantize_pack(resolve(args.pack), finished_outputs(args.crops, "crop", "video"), args.frames)
    _say(f"int8 encoder: {target} (listed in {target.parent / 'pack.toml'} as encoder_int8); "
         "encode.precision = \"auto\" (the default) runs it where the CPU has VNNI or AMX, \"int8\" everywhere")
    return 0


def cmd_models_embed_mesh(args: argparse.Namespace) -> int:
    from .fit.embedding import DeriveConfig, embed_pack

    source = Path(args.embedding) if args.embedding else None
    if source is None:
        _say(f"measuring where Face Mesh's points sit on the head of {args.pack} ({args.views} renders)")
    from .encoder.packs import PackError
    from .fit import EmbeddingError
    from .heads import HeadModelError

    try:
        path, figures = embed_pack(args.pack, DeriveConfig(views=args.views, seed=args.seed), source)
    except (PackError, EmbeddingError, HeadModelError) as e:
        raise CliError(str(e)) from None
    error = figures.get("held_out_error_px", {})
    measured = (f"; held-out reprojection error median {error['median']} px, p95 {error['p95']} px (512 crop)"
                if error.get("median") is not None else "")
    _say(f"Face Mesh embedding: {path} ({figures.get('points', 468)} points{measured}), listed in "
         f"{path.parent / 'pack.toml'} as mesh_embedding")
    return 0


def cmd_shards_validate(args: argparse.Namespace) -> int:
    from .dataset.validate import iter_problems

    root = dataset_root(args.dir)
    problems = 0
    for problem in iter_problems(root):
        problems += 1
        _say(str(problem))
    _say(f"{root}: {'no problems' if not problems else f'{problems} problem(s)'}")
    return 1 if problems else 0


def cmd_stats(args: argparse.Namespace) -> int:
    from .dataset.stats import dataset_stats, to_markdown

    root = dataset_root(args.dir)
    stats = dataset_stats(root, name=args.name)
    print(dumps(stats, indent=2) if args.format == "json" else to_markdown(stats))
    return 0


def _clips_index(workdir: str) -> list[dict]:
    from .qa.server import NoRenderRecords, clip_entry

    renders = finished(workdir, "render")
    if not renders:
        raise NoRenderRecords(f"{workdir}: no finished render records; run the pipeline through the render stage "
                              f"first (vtfset run ... --until render)")
    far = far_clips(r.result for r in finished(workdir, "identity").values())
    index = []
    for clip, result in sorted(renders.items()):
        entry = clip_entry(clip, result.result, str(result.dir.relative_to(Path(workdir).resolve())),
                           result.result.get("subject"))
        entry["flags"] = clip_flags(entry.get("flags", []), clip in far)  # the subject's other clips disagree
        index.append(entry)
    return index


def cmd_qa_serve(args: argparse.Namespace) -> int:
    import getpass

    from .qa.server import serve

    index = _clips_index(args.workdir)
    try:
        serve(Path(args.workdir), index, host=args.host, port=args.port, reviewer=args.reviewer or getpass.getuser())
    except OSError as e:  # the port is taken, or the host is not this machine's
        raise CliError(f"cannot serve on {args.host}:{args.port} ({e.strerror or e}); choose another with --port") from None
    return 0


def cmd_qa_export(args: argparse.Namespace) -> int:
    from .qa.decisions import decisions_path, export, load_decisions, write_export

    index = _clips_index(args.workdir)
    log = decisions_path(args.workdir)
    target = Path(args.out) if args.out else Path(args.workdir) / "qa" / "export.json"
    if target.resolve() == log.resolve() or (target.exists() and log.exists() and target.samefile(log)):
        raise CliError(f"--out {target}: that is the workspace's decision log; the export goes anywhere else")
    if args.out and target.exists() and not args.force:
        raise CliError(f"{target} exists: choose another --out, or --force to replace it")
    lists = export(load_decisions(log), [e["clip"] for e in index])
    out = write_export(target, lists)
    _say(f"{out}: " + ", ".join(f"{len(v)} {k}" for k, v in lists.items()) +
         "; the shard stage leaves rejected clips out on the next `vtfset run`")
    return 0


def _early_records(workdir: str) -> dict[str, dict]:
    """Each cropped clip's figures and flags from the stages run so far (track to agree)."""
    from .qa.upstream import upstream_record

    config = load_workspace(workdir)[1]
    ran = {s.name for s in recipe_stages(config)}
    results = {name: finished(workdir, name) if name in ran else {} for name in ("mesh", "fit", "agree")}
    clips = {c["id"]: c for r in finished(workdir, "track").values() for c in r.result.get("clips", [])}
    return {clip: upstream_record(clips.get(clip, {}), crop.result,
                                  *(results[n][clip].result if clip in results[n] else {} for n in ("mesh", "fit", "agree")))
            for clip, crop in finished(workdir, "crop").items()}


def cmd_qa_calibrate(args: argparse.Namespace) -> int:
    from .qa.calibrate import calibrate, format_report, fragment

    if not 50 <= args.percentile < 100:
        raise CliError(f"--percentile {args.percentile}: expected 50 <= p < 100")
    if args.out and Path(args.out).exists() and not args.force:
        raise CliError(f"{args.out} exists: choose another --out, or --force to replace it")
    config = load_workspace(args.workdir)[1]
    records = _early_records(args.workdir) if args.early else \
        {item: result.result for item, result in finished(args.workdir, "render").items()}
    if not records:
        raise CliError(f"{args.workdir}: no rendered clips to calibrate on (run the recipe through its render stage, "
                       "or --early for the figures of the stages run so far)" if not args.early else
                       f"{args.workdir}: no cropped clips to calibrate on (run the recipe through its crop stage)")
    report = calibrate(records, config, args.percentile)
    text = fragment(report, args.workdir)
    if args.json:
        print(dumps(report))
    else:
        print(format_report(report) + "\n\n" + text, end="")
    if args.out:
        partial = Path(str(args.out) + ".partial")
        partial.write_text(text, encoding="utf-8")
        partial.replace(args.out)
        _say(f"{args.out}: the suggested thresholds (paste them into your recipe)")
    return 0


def cmd_qa_defects(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import av

    from .manifest import write_manifest_csv
    from .qa.defects import KINDS, NEEDS_FACES, faces, inject, read_video, write_video

    kinds = args.kind or list(KINDS)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise CliError(f"--kind {', '.join(unknown)}: expected one of {', '.join(KINDS)}")
    videos = load_manifest(args.manifest)
    out = Path(args.out)
    for kind in kinds:
        if (out / kind / "manifest.csv").exists() and not args.force:
            raise CliError(f"{out / kind / 'manifest.csv'} exists: choose another --out, or --force to replace it")
    written: dict[str, list] = {k: [] for k in kinds}
    failed = 0
    for video in videos:
        try:
            source = read_video(video.path)
            located = faces(source.frames) if set(kinds) & set(NEEDS_FACES) else None
        except (OSError, ValueError, av.error.FFmpegError) as e:
            _say(f"{video.video_id}: skipped ({e})")
            failed += 1
            continue
        for kind in kinds:
            (out / kind).mkdir(parents=True, exist_ok=True)
            target = out / kind / f"{video.video_id}.mp4"
            try:
                write_video(target, inject(source, kind, seed=len(written[kind]), located=located))
            except ValueError as e:
                _say(f"{video.video_id}: no {kind} defect ({e})")
                failed += 1
                continue
            written[kind].append(replace(video, path=str(target.resolve()), start=None, end=None))
        _say(f"{video.video_id}: {', '.join(kinds)}")
    for kind, rows in written.items():
        if rows:
            write_manifest_csv(out / kind / "manifest.csv", rows)
            _say(f"{out / kind / 'manifest.csv'}: {len(rows)} video(s) with {kind}")
    return 1 if failed else 0


def cmd_qa_sync_model(args: argparse.Namespace) -> int:
    from .media.sync import SyncModelError
    from .media.sync_training import distributions, fit, leave_one_out, summary, workspace_clips

    if args.out and Path(args.out).exists() and not args.force:
        raise CliError(f"{args.out} exists: choose another --out, or --force to replace it")
    config = [load_workspace(workdir)[1] for workdir in args.workdir][0]  # each one's own check, first one's config
    clips = workspace_clips(args.workdir)
    _say(f"{len(clips)} clip(s) with a finished mesh in {', '.join(args.workdir)}")
    try:
        rows = leave_one_out(clips, config.sync, components=args.components, ridge=args.ridge, shift_s=args.shift)
    except SyncModelError as e:
        raise CliError(str(e)) from None
    report = {"summary": summary(rows, args.shift), "distributions": distributions(rows), "clips": rows}
    if args.json:
        print(dumps(report))
    else:
        print(f"{'clip':<24} {'in sync':>18} {'audio late':>18} {'audio early':>18} {'other audio':>18}")
        for row in rows:
            cells = [f"{r['lag_frames'] if r['lag_frames'] is not None else float('nan'):+6.1f} "
                     f"{r['confidence'] if r['confidence'] is not None else float('nan'):4.1f} "
                     f"{(r['flag'] or '-')[:6]:>6}" for r in (row[c] for c in ("in_sync", "audio_late", "audio_early", "other_audio"))]
            print(f"{row['clip']:<24} " + " ".join(f"{c:>18}" for c in cells))
        print("(each cell: lag in frames, confidence, flag; each clip judged by a model trained without it)")
        for key, value in report["summary"].items():
            print(f"  {key}: {value}")
    if args.out:
        model = fit(clips, components=args.components, ridge=args.ridge,
                    info={"clips": [c.id for c in clips], "command": "vtfset qa sync-model " + " ".join(sys.argv[3:]),
                          "leave_one_out": report["summary"]})
        partial = Path(str(args.out) + ".partial")
        model.save(partial)
        partial.replace(args.out)
        _say(f"{args.out}: trained on all {len(clips)} clips; use it with sync.model = \"{Path(args.out).resolve()}\"")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import main as bench_main

    return bench_main(args.kind, args.json, Path(args.workdir), args.repeats, args.encoder, args.precision,
                      corpus=Path(args.corpus) if args.corpus else None)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vtfset", description="Build 3D talking-face datasets (3D-VTFSET recipe).")
    p.add_argument("--version", action="version", version=f"vtfset {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the pipeline over a manifest into a workspace (resumes)")
    r.add_argument("--pipeline", default=None, help="recipe TOML, e.g. pipelines/vtfset.toml (default: the one "
                   "the workspace last ran)")
    r.add_argument("--manifest", default=None, help="CSV or JSONL manifest, see manifests/README.md (default: the "
                   "one the workspace last ran)")
    r.add_argument("--workdir", required=True, help="workspace folder (created if missing)")
    r.add_argument("--pack", default=None, help="model pack folder, relative to the current directory (overrides "
                   "the recipe's encode.pack; e.g. the folder `vtfset models export-deca --out` wrote)")
    r.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="where items run: local process pool, or a Ray cluster (docs/distributed.md)")
    r.add_argument("--address", default=None,
                   help="Ray cluster address for --executor ray (host:6379, ray://host:10001, auto; "
                        "default: RAY_ADDRESS, a cluster started on this machine, else a new local one)")
    r.add_argument("--workers", type=int, default=None, help="worker processes (default: the recipe's, 0 = cores)")
    r.add_argument("--until", default=None, help=f"last stage to run ({', '.join(stage_names())})")
    r.add_argument("--allow-failures", action="store_true",
                   help="exit 0 even when some items failed (in-the-wild corpora always have some)")
    r.set_defaults(fn=cmd_run)

    s = sub.add_parser("status", help="per-stage counts of done, failed, pending and blocked items")
    s.add_argument("workdir")
    s.add_argument("--json", action="store_true")
    s.add_argument("--verify", action="store_true",
                   help="check each stage's models and packs again (loads them: seconds) instead of trusting "
                        "what the last run found")
    s.set_defaults(fn=cmd_status)

    d = sub.add_parser("demo", help="run every built stage on generated demo input")
    d.add_argument("--workdir", default="vtfset-demo")
    d.add_argument("--workers", type=int, default=None)
    d.set_defaults(fn=cmd_demo)

    y = sub.add_parser("synth", help="render a corpus of stand-in heads talking, with ground truth")
    y.add_argument("--out", required=True, help="folder for videos/, truth/ and manifest.csv")
    y.add_argument("--subjects", type=int, default=3)
    y.add_argument("--utterances", type=int, default=2, help="videos per subject")
    y.add_argument("--fps", type=int, default=30)
    y.add_argument("--size", default="640x360", help="WIDTHxHEIGHT, both even")
    y.add_argument("--seconds", type=float, nargs=2, default=(3.0, 4.0), metavar=("MIN", "MAX"),
                   help="each video's length is drawn from this range")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--truth-shards", default=None, metavar="DIR",
                   help="also write the corpus's ground truth as train/val/test shards here (for the trainer); "
                        "a new or empty folder")
    y.add_argument("--split", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                   help="the truth shards' split shares (subject-disjoint; a 0 leaves that split out)")
    y.set_defaults(fn=cmd_synth)
    mo = sub.add_parser("models", help="check, build and export encoder model packs")
    models = mo.add_subparsers(dest="models_command", required=True)
    mc = models.add_parser("check", help="does an ONNX model meet the DECA-compatible encoder contract?")
    mc.add_argument("model", help="an .onnx file")
    mc.add_argument("--batch", type=int, default=8, help="frames in the timed batch")
    mc.set_defaults(fn=cmd_models_check)
    me = models.add_parser("export-deca", help="build a deca pack from DECA's checkpoint and FLAME's model")
    me.add_argument("--checkpoint", required=True, help="DECA's deca_model.tar (yours; vtfset never ships it)")
    me.add_argument("--flame", required=True, help="FLAME's generic_model.pkl (yours; vtfset never ships it)")
    me.add_argument("--out", required=True, help="pack folder to create (must not exist or be empty)")
    me.set_defaults(fn=cmd_models_export_deca)
    mt = models.add_parser("train-standin", help="render the stand-in head and train the bundled stand-in encoder")
    mt.add_argument("--seed", type=int, default=None, help="renders and training seed (default: the shipped one)")
    mt.add_argument("--samples", type=int, default=None, help="training renders (default: the shipped recipe's)")
    mt.add_argument("--epochs", type=int, default=None, help="stage 1 epochs (default: the shipped recipe's)")
    mt.add_argument("--refine-epochs", type=int, default=None,
                    help="stage 2 epochs, on the faces stage 1 aligns (0: stage 1 alone, as the v1 encoder)")
    mt.add_argument("--out", default=None, help="pack folder to write (default: the bundled pack, vtfset/assets)")
    mt.set_defaults(fn=cmd_models_train_standin)

    mq = models.add_parser("quantize", help="add an int8 encoder to a pack, calibrated on a workspace's crops")
    mq.add_argument("pack", help="a pack folder (or 'standin' for the bundled one)")
    mq.add_argument("--crops", required=True, help="a workspace whose crop stage has finished clips")
    mq.add_argument("--frames", type=int, default=256, help="calibration frames")
    mq.set_defaults(fn=cmd_models_quantize)

    mm = models.add_parser("embed-mesh", help="give a pack's head its Face Mesh embedding (measured, or a file)")
    mm.add_argument("--pack", required=True, help="a pack folder (or 'standin' for the bundled one)")
    mm.add_argument("--embedding", default=None,
                    help="a published FLAME-to-MediaPipe embedding file to use instead of measuring (docs/deca.md)")
    mm.add_argument("--views", type=int, default=48, help="renders the embedding is measured on")
    mm.add_argument("--seed", type=int, default=0, help="seed of the render views")
    mm.set_defaults(fn=cmd_models_embed_mesh)

    q = sub.add_parser("qa", help="the QA review browser and its decisions")
    qa = q.add_subparsers(dest="qa_command", required=True)
    qs = qa.add_parser("serve", help="serve the review page for a workspace (binds 127.0.0.1 unless --host)")
    qs.add_argument("workdir")
    qs.add_argument("--port", type=int, default=8765)
    qs.add_argument("--host", default="127.0.0.1")
    qs.add_argument("--reviewer", default=None, help="name saved with each decision (default: the OS user)")
    qs.set_defaults(fn=cmd_qa_serve)
    qe = qa.add_parser("export", help="write the accepted / rejected / unreviewed lists")
    qe.add_argument("workdir")
    qe.add_argument("--out", default=None, help="JSON file (default W/qa/export.json, replaced each time)")
    qe.add_argument("--force", action="store_true", help="replace an existing --out")
    qe.set_defaults(fn=cmd_qa_export)

    qc = qa.add_parser("calibrate", help="every QA metric's distribution and flag rate, and thresholds to paste")
    qc.add_argument("workdir")
    qc.add_argument("--percentile", type=float, default=95.0, help="suggested thresholds at this percentile of "
                    "the clips (100 minus it where lower is worse)")
    qc.add_argument("--out", default=None, help="also write the recipe fragment to this file")
    qc.add_argument("--force", action="store_true", help="replace an existing --out")
    qc.add_argument("--json", action="store_true", help="the report as JSON")
    qc.add_argument("--early", action="store_true", help="a workspace not rendered (a defect corpus run to its crop "
                    "or mesh stage): the figures and flags of the stages run so far")
    qc.set_defaults(fn=cmd_qa_calibrate)
    qd = qa.add_parser("defects", help="copies of a manifest's videos, each with one injected defect, to check "
                       "that the flags catch them")
    qd.add_argument("--manifest", required=True)
    qd.add_argument("--out", required=True, help="folder: OUT/KIND/VIDEO.mp4 and OUT/KIND/manifest.csv")
    qd.add_argument("--kind", action="append", default=None, help="a defect (repeat; default all: blur, frozen, "
                    "shake, occluded_mouth, second_face, still)")
    qd.add_argument("--force", action="store_true", help="replace existing manifests")
    qd.set_defaults(fn=cmd_qa_defects)
    qm = qa.add_parser("sync-model", help="check the sync model on finished clips (leave-one-out), and train one")
    qm.add_argument("--workdir", action="append", required=True, help="a workspace with finished mesh clips (repeat)")
    qm.add_argument("--out", default=None, help="write a model trained on every clip (for sync.model)")
    qm.add_argument("--force", action="store_true", help="replace an existing --out")
    qm.add_argument("--components", type=int, default=3, help="canonical components used")
    qm.add_argument("--ridge", type=float, default=0.1, help="ridge added to each side's covariance")
    qm.add_argument("--shift", type=float, default=0.2, help="audio shift of the offset check, seconds")
    qm.add_argument("--json", action="store_true", help="the whole report as JSON")
    qm.set_defaults(fn=cmd_qa_sync_model)

    sh = sub.add_parser("shards", help="check a dataset's shards")
    shards = sh.add_subparsers(dest="shards_command", required=True)
    sv = shards.add_parser("validate", help="checksums, schema, shapes, audio length, NaN, duplicates, leaks")
    sv.add_argument("dir", help="a dataset folder (W/stats/dataset) or a workspace")
    sv.set_defaults(fn=cmd_shards_validate)
    st = sub.add_parser("stats", help="a dataset's Table 1 row, per-split counts and histograms")
    st.add_argument("dir", help="a dataset folder (W/stats/dataset) or a workspace")
    st.add_argument("--format", choices=["md", "json"], default="md")
    st.add_argument("--name", default=None, help="the dataset's name in the table")
    st.set_defaults(fn=cmd_stats)

    from .trainer.commands import add_commands as add_trainer_commands

    add_trainer_commands(sub)

    b = sub.add_parser("bench", help="speed and memory benchmarks (figures in docs/benchmarks.md)")
    b.add_argument("kind", choices=list(BENCH_KINDS), help="what to measure")
    b.add_argument("--json", action="store_true")
    b.add_argument("--workdir", default="vtfset-bench", help="where the generated inputs are kept")
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--encoder", choices=["standin", "deca-sized"], default="standin",
                   help="pipeline bench: the bundled encoder, or a DECA-sized one (random weights)")
    b.add_argument("--precision", choices=["fp32", "int8", "fp16"], default="fp32",
                   help="pipeline bench: encoder precision (fp16 is meant for a GPU)")
    b.add_argument("--corpus", default=None,
                   help="fit bench: a folder with manifest.csv (e.g. real videos) instead of the synthetic corpus")
    b.set_defaults(fn=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    from .dataset.split import SplitError
    from .qa.server import ClipsIndexError
    from .trainer.errors import TrainerError

    args = build_parser().parse_args(argv)
    try:
        return (getattr(args, "fn", None) or args.func)(args)
    except ManifestError as e:
        print(f"error: manifest {e.path} has {len(e.problems)} problem(s); nothing was written", file=sys.stderr)
        for problem in e.problems:
            print(f"  {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except StageRefused as e:
        print(f"error: {e}\nfinished work is kept; fix the cause and run again", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (ConfigError, CliError, WorkspaceError, FileNotFoundError, ClipsIndexError, TrainerError,
            SplitError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (Interrupted, KeyboardInterrupt):
        print("interrupted: finished items are kept; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as e:
        if isinstance(e, BrokenPipeError):
            raise  # the console script's business (vtfset/entry.py)
        # A full disk, a read-only workspace, a folder we may not write: one line, the file and why.
        where = f"{e.filename}: " if e.filename else ""
        print(f"error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
