"""`vtfset run`, `vtfset status` and `vtfset demo`: running a recipe over a manifest into a workspace."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import __version__
from ..atomic import dumps
from ..manifest import load_manifest
from ..runner import RunRefused, pipeline_status
from ..runner.executors import EXECUTORS, ExecutorOptionError, executor_kind
from ..recipe import Recipe, finished_outputs, load_workspace, recipe_file
from ..runner.session import run_recipe
from ..stages import stage_names
from ..workspace import Workspace
from .common import EXIT_FAILED_ITEMS, CliError, check_workers, print_summary, say


def add_commands(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help="run the pipeline over a manifest into a workspace (resumes)")
    r.add_argument("--pipeline", default=None, help="recipe TOML, or a shipped recipe's name: real (your own videos, "
                   "the bundled pack), vtfset (the paper's, with your DECA pack), demo (default: the one the "
                   "workspace last ran)")
    r.add_argument("--manifest", default=None, help="CSV or JSONL manifest, see manifests/README.md (default: the "
                   "one the workspace last ran)")
    r.add_argument("--workdir", required=True, help="workspace folder (created if missing)")
    r.add_argument("--pack", default=None, help="model pack folder, relative to the current directory (overrides "
                   "the recipe's encode.pack; e.g. the folder `vtfset models export-deca --out` wrote)")
    r.add_argument("--executor", choices=list(EXECUTORS), default="local",
                   help="where items run: " + "; ".join(f"{k.name}: {k.help}" for k in EXECUTORS.values()))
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


def execute(pipeline: Path, manifest: Path, workdir: Path, workers: int | None, until: str | None,
            claim: bool = True, executor: str = "local", address: str | None = None, pack: str | None = None) -> dict:
    try:
        executor_kind(executor).check(workers, address)
    except ExecutorOptionError as e:
        raise CliError(str(e)) from None
    recipe = Recipe.load(pipeline)  # refuses a stage list the registry cannot run, before any work
    if pack is not None:
        recipe = Recipe.of(_with_pack(recipe.config, pack))
    config, stages = recipe.config, list(recipe.stages)
    videos = load_manifest(manifest)  # refuses before the workspace is touched
    names = [s.name for s in stages]
    if until is not None and until not in names:
        raise CliError(f"--until {until!r}: not a stage of this recipe, expected one of {', '.join(names)}")
    check_workers(workers)
    ws = Workspace(workdir)
    try:
        summary = run_recipe(stages, config, videos, workdir, workers, until=until, claim=claim,
                             executor=executor, address=address,
                             sources={"pipeline_file": str(pipeline.resolve()), "manifest_file": str(manifest.resolve()),
                                      "pack": None if pack is None else config.encode.pack},
                             announce=lambda text: say(f"vtfset {__version__}: {text} (from {manifest}, {pipeline})"))
    except RunRefused as e:
        print_summary(ws, e.summary["stages"])
        raise
    print_summary(ws, summary["stages"])
    return summary


def announce_dataset(workdir: Path) -> Path | None:
    """After a run: where its dataset is, its Table 1 row and statistics, and how to review it (the
    demo says the same); None when the run did not build one (--until, or failures before it)."""
    tables = finished_outputs(workdir, "stats", "table")
    if not tables:
        return None
    dataset = tables[0].parent
    say(f"\ndataset {dataset} (vtfset shards validate {workdir}):\n{tables[0].read_text()}")
    say(f"review the clips: vtfset qa serve {workdir}   (then open http://127.0.0.1:8765/); "
        f"train on it: vtfset train --shards {workdir} --out RUN")
    return dataset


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
    say(f"rerunning {args.workdir} with its recorded recipe {pipeline} and manifest {manifest}"
         if not (args.pipeline or args.manifest) else f"{args.workdir}: recorded "
         f"{'manifest ' + manifest if not args.manifest else 'recipe ' + pipeline}")
    return pipeline, manifest, args.pack or snapshot.get("pack")


def cmd_run(args: argparse.Namespace) -> int:
    pipeline, manifest, pack = _recorded_sources(args)
    summary = execute(recipe_file(pipeline), Path(manifest), Path(args.workdir), args.workers, args.until,
                      executor=args.executor, address=args.address, pack=pack)
    announce_dataset(Path(args.workdir))
    say(f"status: vtfset status {args.workdir}")
    failed = _failed(summary)
    if failed and not args.allow_failures:
        say(f"{failed} item(s) failed (exit code {EXIT_FAILED_ITEMS}; --allow-failures when failures are expected)")
        return EXIT_FAILED_ITEMS
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    ws, recipe, videos, snapshot = load_workspace(args.workdir)
    config = recipe.config
    stages = pipeline_status(list(recipe.stages), config, videos, ws, until=snapshot.get("until"), verify=args.verify)
    if args.json:
        print(dumps({"workspace": str(ws.root), "recipe": config.name, "videos": len(videos),
                     "stages": stages}, sort_keys=False, indent=2))
    else:
        say(f"workspace {ws.root}: recipe {config.name!r}, {len(videos)} video(s)")
        print_summary(ws, stages)
    return 0
