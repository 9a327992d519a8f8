"""`vtfset models ...`: checking, building, exporting and quantizing encoder model packs."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..recipe import finished_outputs
from .common import CliError, say
from .outputs import check_output


def add_commands(sub: argparse._SubParsersAction) -> None:
    mo = sub.add_parser("models", help="check, build and export encoder model packs")
    models = mo.add_subparsers(dest="models_command", required=True)
    mc = models.add_parser("check", help="does an ONNX model meet the DECA-compatible encoder contract?")
    mc.add_argument("model", help="an .onnx file")
    mc.add_argument("--batch", type=int, default=8, help="frames in the timed batch")
    mc.add_argument("--memory-mb", type=int, default=None,
                    help="the most memory one batch may take beyond the loaded model (default 4096)")
    mc.set_defaults(fn=cmd_models_check)
    me = models.add_parser("export-deca", help="build a deca pack from DECA's checkpoint and FLAME's model")
    me.add_argument("--checkpoint", required=True, help="DECA's deca_model.tar (yours; vtfset never ships it)")
    me.add_argument("--flame", required=True, help="FLAME's generic_model.pkl (yours; vtfset never ships it)")
    me.add_argument("--out", required=True, help="pack folder to create (must not exist or be empty)")
    me.add_argument("--landmarks", default=None,
                    help="DECA's landmark_embedding.npy (yours): QA's landmark figures measure with its 68 points "
                         "(without it, with a Face Mesh embedding from `vtfset models embed-mesh`, or not at all)")
    me.set_defaults(fn=cmd_models_export_deca, extra="tools")
    mt = models.add_parser("train-standin", help="render the stand-in head and train the bundled stand-in encoder")
    mt.add_argument("--seed", type=int, default=None, help="renders and training seed (default: the shipped one)")
    mt.add_argument("--samples", type=int, default=None, help="training renders (default: the shipped recipe's)")
    mt.add_argument("--epochs", type=int, default=None, help="stage 1 epochs (default: the shipped recipe's)")
    mt.add_argument("--refine-epochs", type=int, default=None,
                    help="stage 2 epochs, on the faces stage 1 aligns (0: stage 1 alone, as the v1 encoder)")
    mt.add_argument("--out", default=None, help="pack folder to write (default: the bundled pack, vtfset/assets)")
    mt.set_defaults(fn=cmd_models_train_standin, extra="tools")

    mq = models.add_parser("quantize", help="add an int8 encoder to a pack, calibrated on a workspace's crops")
    mq.add_argument("pack", help="a pack folder (or 'standin' for the bundled one)")
    mq.add_argument("--crops", required=True, help="a workspace whose crop stage has finished clips")
    mq.add_argument("--frames", type=int, default=256, help="calibration frames")
    mq.set_defaults(fn=cmd_models_quantize, extra="tools")

    mm = models.add_parser("embed-mesh", help="give a pack's head its Face Mesh embedding (measured, or a file)")
    mm.add_argument("--pack", required=True, help="a pack folder (or 'standin' for the bundled one)")
    mm.add_argument("--embedding", default=None,
                    help="a published FLAME-to-MediaPipe embedding file to use instead of measuring (docs/deca.md)")
    mm.add_argument("--views", type=int, default=48, help="renders the embedding is measured on")
    mm.add_argument("--seed", type=int, default=0, help="seed of the render views")
    mm.add_argument("--out", default=None, help="write a copy of the pack with the embedding to this new folder "
                    "(needed for the bundled standin pack, which lives inside the installed package)")
    mm.set_defaults(fn=cmd_models_embed_mesh, extra="tools")

    mb = models.add_parser("build-head", help="convert ICT-FaceKit's head (MIT) into the stand-in's head asset "
                           "(FLAME's layout; docs/models.md)")
    mb.add_argument("--ict", required=True, help="ICT-FaceKit's FaceXModel folder (github.com/ICT-VGL/ICT-FaceKit)")
    mb.add_argument("--out", required=True, help="the asset to write (.npz), e.g. standin_head_v3.npz")
    mb.add_argument("--force", action="store_true", help="replace an existing file")
    mb.set_defaults(fn=cmd_models_build_head, extra="tools")


def cmd_models_check(args: argparse.Namespace) -> int:
    from ..encoder.contract import CHECK_MEMORY_MB, check_model

    if not Path(args.model).is_file():
        raise CliError(f"{args.model}: no such file")
    if args.batch < 1:
        raise CliError(f"--batch {args.batch}: expected at least 1 frame")
    memory_mb = CHECK_MEMORY_MB if args.memory_mb is None else args.memory_mb
    if memory_mb < 64:
        raise CliError(f"--memory-mb {memory_mb}: expected at least 64")
    report = check_model(args.model, batch=args.batch, memory_mb=memory_mb)
    say(report.text())
    return 0 if report.ok else 1


def cmd_models_export_deca(args: argparse.Namespace) -> int:
    from ..encoder.deca_export import DecaExportError, export_deca

    check_output(args.out, folder=True)
    say(f"exporting {args.checkpoint} and {args.flame} to a deca pack (two ResNet-50s: seconds to a minute)")
    try:
        report = export_deca(Path(args.checkpoint), Path(args.flame), Path(args.out),
                             Path(args.landmarks) if args.landmarks else None, log=lambda line: say(f"  {line}"))
    except DecaExportError as e:
        raise CliError(str(e)) from None
    differences = report["max_abs_difference"]
    say(f"loaded E_flame, E_detail and D_detail strictly from {args.checkpoint}"
         + (f" (ignored entries: {', '.join(report['checkpoint']['ignored_entries'])})"
            if report["checkpoint"]["ignored_entries"] else ""))
    say(f"validated the FLAME model {args.flame}" + (f" and its landmark file {args.landmarks}" if args.landmarks else ""))
    say(f"ONNX Runtime vs torch, max abs difference: encoder {differences['encoder']:.2g}, "
         f"detail decoder {differences['detail_decoder']:.2g} (allowed {report['tolerance']:g})")
    for role, path in report["files"].items():
        say(f"  {role}: {path}")
    if not args.landmarks:
        say("no --landmarks: QA's landmark error, bad-frame share and jitter stay unmeasured until the pack has "
            f"DECA's landmark file or a Face Mesh embedding (vtfset models embed-mesh --pack {report['out']})")
    say(f"wrote the deca pack {report['out']} in {report['seconds']:.0f} s; use it with\n"
         f"  vtfset run --pipeline pipelines/vtfset.toml --manifest M --workdir W --pack {report['out']}\n"
         f"(or in a recipe: [encode] pack = \"{Path(report['out']).resolve()}\")")
    return 0


def cmd_models_train_standin(args: argparse.Namespace) -> int:
    from ..encoder.standin_train import config_from_args, train_standin

    # Two samples at least: training normalises each target by its spread over the samples.
    for name, value, least in (("--samples", args.samples, 2), ("--epochs", args.epochs, 1),
                               ("--refine-epochs", args.refine_epochs, 0)):
        if value is not None and value < least:
            raise CliError(f"{name} {value}: expected at least {least}")
    if args.out and Path(args.out).exists() and (not Path(args.out).is_dir() or any(Path(args.out).iterdir())):
        raise CliError(f"--out {args.out}: exists and is not an empty folder; choose a new one (the pack is written "
                       "there, and an hour's training must not end on a name that is taken)")
    config = config_from_args(args.seed, args.samples, args.epochs, args.refine_epochs)
    say(f"training the stand-in encoder: seed {config.seed}, {config.samples} renders, {config.epochs} + "
         f"{config.refine_epochs} epochs (the shipped recipe takes about an hour on 2 cores)")
    result = train_standin(config, out=Path(args.out) if args.out else None, log=say)
    say(f"done: {result.onnx_path} (rendering {result.seconds_rendering:.0f} s, training {result.seconds_training:.0f} s)")
    return 0


def cmd_models_quantize(args: argparse.Namespace) -> int:
    from ..packs import PackError, load_pack, resolve
    from ..encoder.quantize import QuantizeError, quantize_pack

    if args.frames < 1:
        raise CliError(f"--frames {args.frames}: expected at least 1 calibration frame")
    try:
        load_pack(resolve(args.pack))  # the pack first: it is what the command changes
        target = quantize_pack(resolve(args.pack), finished_outputs(args.crops, "crop", "video"), args.frames)
    except (PackError, QuantizeError) as e:
        raise CliError(str(e)) from None
    say(f"int8 encoder: {target} (listed in {target.parent / 'pack.toml'} as encoder_int8); "
         "encode.precision = \"auto\" (the default) runs it where the CPU has VNNI or AMX, \"int8\" everywhere")
    return 0


def cmd_models_embed_mesh(args: argparse.Namespace) -> int:
    from ..fit.embedding import DeriveConfig, embed_pack

    source = Path(args.embedding) if args.embedding else None
    if source is None:
        say(f"measuring where Face Mesh's points sit on the head of {args.pack} ({args.views} renders)")
    from ..heads import HeadModelError
    from ..packs import EmbeddingError, PackError

    from ..packs.files import resolve

    pack = resolve(args.pack)
    if args.out:
        import shutil

        check_output(args.out, folder=True)
        shutil.copytree(pack, args.out, dirs_exist_ok=True)
        pack = Path(args.out)
    else:  # the pack itself gets the file: never the bundled one inside the installed package
        check_output(pack / "mesh_embedding.npz", force=True, option="--pack")
    try:
        path, figures = embed_pack(pack, DeriveConfig(views=args.views, seed=args.seed), source)
    except (PackError, EmbeddingError, HeadModelError) as e:
        raise CliError(str(e)) from None
    error = figures.get("held_out_error_px", {})
    measured = (f"; held-out reprojection error median {error['median']} px, p95 {error['p95']} px (512 crop)"
                if error.get("median") is not None else "")
    say(f"Face Mesh embedding: {path} ({figures.get('points', 468)} points{measured}), listed in "
         f"{path.parent / 'pack.toml'} as mesh_embedding")
    return 0


def cmd_models_build_head(args: argparse.Namespace) -> int:
    from ..heads.ict_build import FaceKitError, write_asset

    out = check_output(args.out, force=args.force)
    if out.suffix != ".npz":
        raise CliError(f"--out {out}: expected a .npz file")
    say(f"converting {args.ict} (ICT-FaceKit: 158 meshes, about 30 s)")
    try:
        path = write_asset(Path(args.ict), out)
    except FaceKitError as e:
        raise CliError(str(e)) from None
    say(f"head asset: {path} ({path.stat().st_size / 1e6:.1f} MB); ICT-FaceKit's MIT licence notice goes beside it "
        "wherever it ships (vtfset/assets/ICT-FaceKit-LICENSE.txt)")
    return 0
