"""The ``gsffs`` command line: a small registry of subcommands.

A subcommand is a function ``run(args) -> int`` registered with ``@command(name, help)`` and,
optionally, an ``add_arguments(parser)`` function. Subcommands are thin: they parse, call the
library and print; the CLI sits on top and nothing imports it.

Bad input (InputError) prints one line on stderr and exits with status 2, no traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from gsffs.errors import InputError

EXIT_INPUT_ERROR = 2


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    run: Callable[[argparse.Namespace], int]
    add_arguments: Callable[[argparse.ArgumentParser], None] | None


COMMANDS: dict[str, Command] = {}


def command(
    name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None] | None = None
) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    """Register ``run(args) -> int`` as subcommand ``name``."""

    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        if name in COMMANDS and COMMANDS[name].run is not run:
            raise ValueError(f"subcommand {name!r} registered twice")
        COMMANDS[name] = Command(name, help, run, add_arguments)
        return run

    return register


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="gsffs", description="Gaussian Splatting Feature Fields for visual localization"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        if cmd.add_arguments is not None:
            cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse ``argv`` and run the subcommand; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except InputError as e:
        print(f"gsffs {args.command}: error: {e}", file=sys.stderr)
        return EXIT_INPUT_ERROR


# ---- scene-info --------------------------------------------------------------------------


def _add_format_option(p: argparse.ArgumentParser) -> None:
    from gsffs.data import FORMATS

    p.add_argument(
        "--format",
        default="auto",
        choices=("auto", *FORMATS),
        help="scene layout (default: auto, which detects it)",
    )


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    """--data / --format / --downscale, shared by every subcommand that reads a scene."""
    p.add_argument("--data", required=True, help="scene folder or file")
    _add_format_option(p)
    p.add_argument(
        "--downscale", type=float, default=1.0, help="working resolution = native / F (default 1)"
    )


def _scene_info_arguments(p: argparse.ArgumentParser) -> None:
    add_data_arguments(p)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def format_summary(s: dict) -> str:
    """The human form of Scene.summary()."""
    sc = s["scale"]
    lines = [
        f"format:      {s['format']}  ({s['path']})",
        f"images:      {s['num_images']}  " + "  ".join(f"{k}={v}" for k, v in s["splits"].items()),
        "resolution:  "
        + ", ".join(f"{k} ({v})" for k, v in s["resolutions"].items())
        + f"  [native {', '.join(s['native_resolutions'])}]",
    ]
    for c in s["intrinsics"]:
        lines.append(
            f"intrinsics:  fx={c['fx']:.2f} fy={c['fy']:.2f} cx={c['cx']:.2f} cy={c['cy']:.2f}"
            f" {c['width']}x{c['height']} ({c['images']} images)"
        )
    if s["num_distinct_intrinsics"] > len(s["intrinsics"]):
        lines.append(f"             ... {s['num_distinct_intrinsics']} distinct in all")
    lines += [
        f"undistorted: {s['undistorted_on_load']} images (lens distortion removed on load)",
        f"depth:       {'yes' if s['has_depth'] else 'no'}",
        f"masks:       {'yes' if s['has_masks'] else 'no'}",
        f"points:      {s['num_points']}",
        "bbox:        "
        + " x ".join(f"{v:.3g}" for v in sc["bbox_extent"])
        + f" (from {sc['bbox_from']})",
        f"camera dist: {sc['median_camera_distance']:.4g} (median, to the {sc['center_from']})",
    ]
    if "pseudo_gt" in s["source"]:
        lines.append(f"pseudo-GT:   {s['source']['pseudo_gt']}")
    lines += [f"note:        {n}" for n in s["notes"]]
    return "\n".join(lines)


@command(
    "scene-info",
    "summarise a scene: images, splits, cameras, depth, points, scale",
    _scene_info_arguments,
)
def scene_info(args: argparse.Namespace) -> int:
    from gsffs.data import load_scene

    scene = load_scene(args.data, format=args.format, downscale=args.downscale)
    summary = scene.summary()
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


# ---- train / render / eval-nvs ----------------------------------------------------------


def _add_set_option(p: argparse.ArgumentParser, help_text: str) -> None:
    """The repeatable ``--set KEY=VALUE`` config override (collected into ``overrides``)."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"{help_text} (repeatable)",
    )


def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="scene folder or file")
    _add_format_option(p)
    p.add_argument(
        "--out", required=True, help="run folder (created; holds everything the run makes)"
    )
    from gsffs.train.config import TRAIN_PROFILES

    p.add_argument(
        "--profile",
        default="cpu",
        choices=list(TRAIN_PROFILES),
        help=f"named config (default: cpu). {TRAIN_PROFILES.describe()}",
    )
    p.add_argument(
        "--stage",
        default="all",
        choices=["all", "geometry", "features"],
        help="all: geometry then joint phase; geometry: the photometric (GoF) phase only; "
        "features: the joint phase, continuing a geometry run (--resume, or --init RUN)",
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="RUN",
        help="with --stage features: the geometry run to start from",
    )
    p.add_argument("--downscale", type=float, default=None, help="working resolution = native / F")
    p.add_argument("--config", default=None, help="YAML file of config overrides")
    _add_set_option(p, "override one config field, e.g. --set geometry.iterations=500")
    p.add_argument("--resume", action="store_true", help="continue from RUN's last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def resolve_train_config(args: argparse.Namespace):
    """Profile, then the YAML file, then --set, then --downscale: later wins."""
    from gsffs.configs import apply_overrides, load_yaml_overrides, parse_set_args
    from gsffs.train.config import TRAIN_PROFILES

    cfg = TRAIN_PROFILES[args.profile]
    if args.config:
        cfg = apply_overrides(cfg, load_yaml_overrides(args.config))
    cfg = apply_overrides(cfg, parse_set_args(args.overrides))
    if args.downscale is not None:
        cfg = apply_overrides(cfg, {"image_downscale": args.downscale})
    return cfg


@command("train", "train a scene's Gaussians from posed images (GoF style)", _train_arguments)
def train(args: argparse.Namespace) -> int:
    from gsffs.data import load_scene
    from gsffs.train.trainer import Trainer, TrainingError

    cfg = resolve_train_config(args)
    scene = load_scene(args.data, format=args.format, downscale=cfg.image_downscale)
    trainer = Trainer(scene, cfg, args.out)
    until = cfg.geometry.iterations if args.stage == "geometry" else cfg.total_iterations
    resume = args.resume
    if args.stage == "features":
        trainer.start_from_geometry(args.init)
        resume = True
    try:
        result = trainer.train(until=until, resume=resume, progress=not args.quiet)
    except TrainingError as e:
        print(f"gsffs train: stopped: {e}", file=sys.stderr)
        return 1
    print(
        f"trained {result['iterations']} iterations in {result['seconds']:.0f} s: "
        f"{result['gaussians']} Gaussians -> {args.out}/model/"
    )
    return 0


def _model_data_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="run folder or its model/scene.safetensors")
    p.add_argument("--data", required=True, help="scene folder or file")
    _add_format_option(p)
    p.add_argument("--split", default="query", help="which split (default: query)")
    p.add_argument(
        "--downscale", type=float, default=None, help="working resolution (default: the model's)"
    )


def _load_model_and_scene(args: argparse.Namespace):
    from gsffs.data import load_scene
    from gsffs.errors import InputError
    from gsffs.model.scene_file import SceneModel

    model = SceneModel.load(args.model)
    downscale = model.downscale if args.downscale is None else args.downscale
    scene = load_scene(args.data, format=args.format, downscale=downscale)
    indices = scene.split(args.split)
    if not indices:
        raise InputError(f"the scene has no images in split {args.split!r}", args.data)
    return model, scene, indices


def _render_arguments(p: argparse.ArgumentParser) -> None:
    _model_data_arguments(p)
    p.add_argument("--out", required=True, help="folder for the PNG renders")


@command(
    "render", "render RGB and depth images of a trained scene at a split's poses", _render_arguments
)
def render(args: argparse.Namespace) -> int:
    from gsffs.train.nvs import render_split

    model, scene, indices = _load_model_and_scene(args)
    written = render_split(model, scene, indices, args.out)
    print(f"wrote {len(written)} images for {len(indices)} views to {args.out}")
    return 0


def _eval_nvs_arguments(p: argparse.ArgumentParser) -> None:
    _model_data_arguments(p)
    p.add_argument("--json", action="store_true", help="print the full report as JSON")


@command(
    "eval-nvs", "novel-view quality (PSNR, SSIM) of a trained scene on a split", _eval_nvs_arguments
)
def eval_nvs(args: argparse.Namespace) -> int:
    from gsffs.train.nvs import evaluate_nvs

    model, scene, indices = _load_model_and_scene(args)
    report = evaluate_nvs(model, scene, indices)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for r in report["images"]:
            print(f"{r['name']:<40} PSNR {r['psnr']:6.2f} dB  SSIM {r['ssim']:.4f}")
        print(f"{'mean':<40} PSNR {report['mean_psnr']:6.2f} dB  SSIM {report['mean_ssim']:.4f}")
    return 0


# ---- evaluate ------------------------------------------------------------------------------


def _evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--poses", required=True, help="estimated poses (hloc format: name qw qx qy qz tx ty tz)"
    )
    p.add_argument("--data", required=True, help="scene with the ground-truth poses")
    _add_format_option(p)
    p.add_argument("--split", default="query", help="which split is evaluated (default: query)")
    p.add_argument("--json", default=None, metavar="PATH", help="write the full report as JSON")
    p.add_argument("--plot", default=None, metavar="PNG", help="write cumulative error curves")
    p.add_argument("--name", default=None, help="method name in the table (default: the file name)")


@command(
    "evaluate",
    "pose errors, medians and recalls of a pose file (hloc conventions)",
    _evaluate_arguments,
)
def evaluate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gsffs.atomic import write_json_atomic
    from gsffs.data import load_scene
    from gsffs.errors import InputError
    from gsffs.geometry import read_poses
    from gsffs.localize.evaluate import evaluate_poses, markdown_table, plot_cumulative

    scene = load_scene(args.data, format=args.format)
    indices = scene.split(args.split)
    if not indices:
        raise InputError(f"the scene has no images in split {args.split!r}", args.data)
    gt = {scene.names[i]: scene.w2c[i] for i in indices}
    est = read_poses(args.poses)
    metric = bool(scene.source.get("metric", False))
    report = evaluate_poses(est, gt, metric, scene.scale_facts()["median_camera_distance"])
    report["poses"] = str(args.poses)
    name = args.name or Path(args.poses).stem
    print(markdown_table({name: report}))
    if report["num_extra"]:
        print(f"note: {report['num_extra']} estimates name images outside split {args.split!r}")
    if args.json:
        write_json_atomic(args.json, report)
    if args.plot:
        plot_cumulative({name: report}, args.plot)
    return 0


# ---- localize / export-private ------------------------------------------------------------


def _localize_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model", required=True, help="run folder, scene.safetensors, or a private scene"
    )
    p.add_argument("--data", required=True, help="scene with the query (and mapping) images")
    _add_format_option(p)
    p.add_argument("--split", default="query", help="queries: the images of this split")
    p.add_argument("--images", default=None, metavar="LIST", help="or: a file of image names")
    from gsffs.localize.config import LOCALIZE_PROFILES, MODES

    p.add_argument("--mode", default="feature", choices=MODES)
    p.add_argument(
        "--profile",
        default="cpu",
        choices=list(LOCALIZE_PROFILES),
        help=f"refinement steps and learning rates (default: cpu). {LOCALIZE_PROFILES.describe()}",
    )
    _add_set_option(p, "override a refinement setting, e.g. --set fine_steps=200")
    init = p.add_mutually_exclusive_group()
    init.add_argument(
        "--pairs", default=None, help="hloc pairs file (query db) for the initial pose"
    )
    init.add_argument("--init-poses", default=None, help="initial poses (hloc pose file)")
    p.add_argument(
        "--downscale", type=float, default=None, help="working resolution (default: the model's)"
    )
    p.add_argument("--out", required=True, help="pose file to write (timing JSON goes beside it)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (threads divided)")
    p.add_argument("--quiet", action="store_true")


def _query_indices(scene, args) -> list[int]:
    from pathlib import Path

    from gsffs.errors import InputError

    if args.images:
        path = Path(args.images)
        if not path.is_file():
            raise InputError("image list not found", path)
        names = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
        out = []
        for lineno, name in enumerate(names, 1):
            if name not in scene.names:
                raise InputError(f"image {name!r} is not in the scene", path, lineno)
            out.append(scene.index(name))
        return out
    queries = scene.split(args.split)
    if not queries:
        raise InputError(f"the scene has no images in split {args.split!r}", args.data)
    return queries


@command("localize", "estimate query poses by feature / label / RGB alignment", _localize_arguments)
def localize(args: argparse.Namespace) -> int:
    import dataclasses
    from pathlib import Path

    from gsffs.atomic import write_json_atomic
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.data import load_scene
    from gsffs.geometry import read_poses, write_poses
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import Localizer, initial_poses, localize_queries
    from gsffs.localize.retrieval import read_pairs
    from gsffs.model.scene_file import load_model

    model = load_model(args.model)
    downscale = model.downscale if args.downscale is None else args.downscale
    scene = load_scene(args.data, format=args.format, downscale=downscale)
    queries = _query_indices(scene, args)
    cfg = apply_overrides(LOCALIZE_PROFILES[args.profile], parse_set_args(args.overrides))
    localizer = Localizer(model, scene, args.mode, cfg)
    pairs = init = None
    if args.pairs:
        mapping = [scene.names[i] for i in localizer.mapping]
        pairs = read_pairs(args.pairs, [scene.names[i] for i in queries], mapping)
    if args.init_poses:
        init = read_poses(args.init_poses)
    starts = initial_poses(localizer, queries, pairs, init)
    worker_args = {
        "model": str(args.model),
        "data": str(args.data),
        "format": args.format,
        "downscale": downscale,
    }
    poses, records = localize_queries(
        localizer, queries, starts, args.workers, worker_args, progress=not args.quiet
    )
    out = Path(args.out)
    write_poses(out, poses)
    init_file = out.with_name(out.stem + "_init.txt")
    write_poses(init_file, {scene.names[i]: starts[i][0] for i in queries})
    write_json_atomic(
        out.with_suffix(".json"),
        {
            "mode": args.mode,
            "profile": args.profile,
            "config": dataclasses.asdict(cfg),
            "model": str(args.model),
            "data": str(args.data),
            "workers": args.workers,
            "initial_poses": str(init_file),
            "queries": records,
        },
    )
    secs = [r["seconds"] for r in records]
    print(
        f"localized {len(poses)} queries ({args.mode}) in {sum(secs):.0f} s "
        f"({sum(secs) / max(len(secs), 1):.1f} s per query) -> {out}"
    )
    return 0


def _export_private_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="run folder or its model/scene.safetensors")
    p.add_argument("--out", required=True, help="private scene file to write (.safetensors)")


@command(
    "export-private",
    "write the privacy-preserving scene: geometry + labels only",
    _export_private_arguments,
)
def export_private_cmd(args: argparse.Namespace) -> int:
    from gsffs.model.scene_file import SceneModel, export_private

    report = export_private(SceneModel.load(args.model), args.out)
    mib = 1024 * 1024
    print(
        f"private scene -> {args.out}: {report['num_gaussians']} Gaussians, "
        f"{report['private_scene_bytes'] / mib:.2f} MiB (geometry + labels "
        f"{report['private_geometry_and_labels_bytes'] / mib:.2f} MiB, encoders "
        f"{report['encoder_bytes'] / mib:.2f} MiB); "
        f"full scene {report['full_scene_bytes'] / mib:.2f} MiB"
    )
    return 0


# ---- privacy-audit -------------------------------------------------------------------------


def _privacy_audit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--train-scenes",
        nargs="+",
        default=[],
        metavar="RUN",
        help="trained runs with features the inverters learn from (omit both scene options "
        "to generate and train the embedded room family)",
    )
    p.add_argument(
        "--eval-scene",
        default=None,
        metavar="RUN",
        help="the held-out run the attack is scored on (alone, or also among --train-scenes: "
        "its views are split into two disjoint parts by camera position)",
    )
    p.add_argument("--out", required=True, help="output folder (report, examples, weights)")
    from gsffs.audit.config import AUDIT_PROFILES

    p.add_argument(
        "--profile",
        default="default",
        choices=list(AUDIT_PROFILES),
        help=f"named audit config. {AUDIT_PROFILES.describe()}",
    )
    _add_set_option(p, "override an audit setting, e.g. --set iterations=2000")
    p.add_argument("--quiet", action="store_true")


@command(
    "privacy-audit",
    "image inversion attack on feature / label renders, and a storage check of the private scene",
    _privacy_audit_arguments,
)
def privacy_audit(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gsffs.audit.config import AUDIT_PROFILES
    from gsffs.audit.family import build_family
    from gsffs.audit.protocol import run_audit
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.errors import InputError

    cfg = apply_overrides(AUDIT_PROFILES[args.profile], parse_set_args(args.overrides))
    train, evaluate = list(args.train_scenes), args.eval_scene
    if evaluate is None and train:
        raise InputError("--train-scenes needs --eval-scene (the held-out run)")
    if evaluate is None:
        train, evaluate = build_family(
            Path(args.out) / "scenes", cfg.family, cfg.n_threads, progress=not args.quiet
        )
    report = run_audit(train, evaluate, args.out, cfg, progress=not args.quiet)
    for kind, r in report["results"].items():
        print(f"{kind:<13} PSNR {r['psnr']:6.2f} dB  SSIM {r['ssim']:.3f}  LPIPS null")
    print(f"storage check: {'ok' if report['storage_ok'] else 'FAILED'} -> {args.out}/audit.md")
    return 0 if report["storage_ok"] else 1


# ---- demo ----------------------------------------------------------------------------------


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="gsffs_demo", help="output folder (default: ./gsffs_demo)")
    p.add_argument("--quick", action="store_true", help="a smaller, faster run (a smoke test)")
    p.add_argument("--seed", type=int, default=0, help="scene and training seed")
    p.add_argument("--quiet", action="store_true")


@command("demo", "the whole pipeline on the embedded room scene (no download)", _demo_arguments)
def demo(args: argparse.Namespace) -> int:
    from gsffs.demo import run_demo

    run_demo(args.out, quick=args.quick, seed=args.seed, progress=not args.quiet)
    return 0


if __name__ == "__main__":
    sys.exit(main())
