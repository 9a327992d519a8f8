"""`vtfset qa ...`: the review page, its decisions, threshold calibration, defect corpora and the sync model."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..manifest import load_manifest
from ..recipe import finished, load_workspace, workspace_view
from ..stages import declared_flags
from ..qa.index import clips_index, early_records
from ..atomic import dumps
from ..media.sync_training import TrainingOptions
from .common import CliError, add_options, parse_options, say
from .outputs import check_output


def add_commands(sub: argparse._SubParsersAction) -> None:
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
    qf = qa.add_parser("flags", help="every QA flag: the stage that raises it, its figure, threshold, direction "
                       "and meaning")
    qf.add_argument("--pipeline", default=None, help="a recipe (a shipped one's name or a file) for its thresholds "
                    "(default: the settings' defaults)")
    qf.add_argument("--json", action="store_true")
    qf.set_defaults(fn=cmd_qa_flags)
    qm = qa.add_parser("sync-model", help="check the sync model on finished clips (leave-one-out), and train one")
    qm.add_argument("--workdir", action="append", required=True, help="a workspace with finished mesh clips (repeat)")
    qm.add_argument("--out", default=None, help="write a model trained on every clip (for sync.model)")
    qm.add_argument("--force", action="store_true", help="replace an existing --out")
    add_options(qm, TrainingOptions)
    qm.add_argument("--json", action="store_true", help="the whole report as JSON")
    qm.set_defaults(fn=cmd_qa_sync_model)


def cmd_qa_serve(args: argparse.Namespace) -> int:
    import getpass

    from ..qa.server import serve

    if not 0 <= args.port <= 65535:
        raise CliError(f"--port {args.port}: expected 0 to 65535 (0: any free port)")
    index = clips_index(workspace_view(args.workdir))
    try:
        serve(Path(args.workdir), index, host=args.host, port=args.port, reviewer=args.reviewer or getpass.getuser())
    except OSError as e:  # the port is taken, or the host is not this machine's
        raise CliError(f"cannot serve on {args.host}:{args.port} ({e.strerror or e}); choose another with --port") from None
    return 0


def cmd_qa_export(args: argparse.Namespace) -> int:
    from ..qa.decisions import decisions_path, export, load_decisions, write_export

    index = clips_index(workspace_view(args.workdir))
    log = decisions_path(args.workdir)
    default = Path(args.workdir) / "qa" / "export.json"  # the command's own file, replaced each time
    target = check_output(args.out or default, force=args.force, owned=(default,))
    lists = export(load_decisions(log), [e["clip"] for e in index])
    out = write_export(target, lists)
    say(f"{out}: " + ", ".join(f"{len(v)} {k}" for k, v in lists.items()) +
         "; the shard stage leaves rejected clips out on the next `vtfset run`")
    return 0


def cmd_qa_calibrate(args: argparse.Namespace) -> int:
    from ..qa.calibrate import calibrate, format_report, fragment

    if not 50 <= args.percentile < 100:
        raise CliError(f"--percentile {args.percentile}: expected 50 <= p < 100")
    if args.out:
        check_output(args.out, force=args.force)
    config = load_workspace(args.workdir)[1].config
    records = early_records(workspace_view(args.workdir)) if args.early else \
        {item: result.result for item, result in finished(args.workdir, "render").items()}
    if not records:
        raise CliError(f"{args.workdir}: no rendered clips to calibrate on (run the recipe through its render stage, "
                       "or --early for the figures of the stages run so far)" if not args.early else
                       f"{args.workdir}: no cropped clips to calibrate on (run the recipe through its crop stage)")
    report = calibrate(records, config, [flag for _, flag in declared_flags()], args.percentile)
    text = fragment(report, args.workdir)
    if args.json:
        print(dumps(report))
    else:
        print(format_report(report) + "\n\n" + text, end="")
    if args.out:
        partial = Path(str(args.out) + ".partial")
        partial.write_text(text, encoding="utf-8")
        partial.replace(args.out)
        say(f"{args.out}: the suggested thresholds (paste them into your recipe)")
    return 0


def cmd_qa_flags(args: argparse.Namespace) -> int:
    from ..qa.flag import flags_table

    if args.pipeline is None:
        from ..recipe import PipelineConfig

        config = PipelineConfig()
    else:
        from ..recipe import Recipe, recipe_file

        config = Recipe.load(recipe_file(args.pipeline)).config
    rows = [flag.row(stage, config) for stage, flag in declared_flags()]
    print(dumps(rows) if args.json else flags_table(rows), end="" if args.json else "\n")
    return 0


def cmd_qa_defects(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import av

    from ..manifest import write_manifest_csv
    from ..qa.defects import KINDS, NEEDS_FACES, faces, inject, read_video, write_video

    kinds = args.kind or list(KINDS)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise CliError(f"--kind {', '.join(unknown)}: expected one of {', '.join(KINDS)}")
    out = Path(args.out)
    for kind in kinds:
        check_output(out / kind, force=args.force, folder=True)
    videos = load_manifest(args.manifest)
    written: dict[str, list] = {k: [] for k in kinds}
    failed = 0
    for video in videos:
        try:
            source = read_video(video.path)
            located = faces(source.frames) if set(kinds) & set(NEEDS_FACES) else None
        except (OSError, ValueError, av.error.FFmpegError) as e:
            say(f"{video.video_id}: skipped ({e})")
            failed += 1
            continue
        for kind in kinds:
            (out / kind).mkdir(parents=True, exist_ok=True)
            target = out / kind / f"{video.video_id}.mp4"
            try:
                write_video(target, inject(source, kind, seed=len(written[kind]), located=located))
            except ValueError as e:
                say(f"{video.video_id}: no {kind} defect ({e})")
                failed += 1
                continue
            written[kind].append(replace(video, path=str(target.resolve()), start=None, end=None))
        say(f"{video.video_id}: {', '.join(kinds)}")
    for kind, rows in written.items():
        if rows:
            write_manifest_csv(out / kind / "manifest.csv", rows)
            say(f"{out / kind / 'manifest.csv'}: {len(rows)} video(s) with {kind}")
    return 1 if failed else 0


def cmd_qa_sync_model(args: argparse.Namespace) -> int:
    from ..media.sync import SyncModelError
    from ..media.sync_training import distributions, fit, leave_one_out, summary, workspace_clips

    options = parse_options(TrainingOptions, args)
    resolved = [Path(w).resolve() for w in args.workdir]
    twice = next((w for i, w in enumerate(args.workdir) if resolved[i] in resolved[:i]), None)
    if twice is not None:
        raise CliError(f"--workdir {twice} is given twice: each of its clips would be scored twice")
    if args.out:
        check_output(args.out, force=args.force)
    views = [workspace_view(workdir) for workdir in args.workdir]  # each one's own check, the first one's config
    config = views[0].config
    clips = workspace_clips(views)
    say(f"{len(clips)} clip(s) with a finished mesh in {', '.join(args.workdir)}")
    try:
        rows = leave_one_out(clips, config.sync, components=options.components, ridge=options.ridge,
                             shift_s=options.shift)
    except SyncModelError as e:
        raise CliError(str(e)) from None
    report = {"summary": summary(rows, options.shift), "distributions": distributions(rows), "clips": rows}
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
        model = fit(clips, components=options.components, ridge=options.ridge,
                    info={"clips": [c.id for c in clips], "command": "vtfset qa sync-model " + " ".join(sys.argv[3:]),
                          "leave_one_out": report["summary"]})
        partial = Path(str(args.out) + ".partial")
        model.save(partial)
        partial.replace(args.out)
        say(f"{args.out}: trained on all {len(clips)} clips; use it with sync.model = \"{Path(args.out).resolve()}\"")
    return 0
