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
from pathlib import Path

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


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it stops like Ctrl-C (what is done is kept)."""


def _on_sigterm(signum, frame) -> None:
    raise Terminated()


def _install_signal_handlers() -> None:
    """Ctrl-C and SIGTERM stop the command cleanly (exit 130 / 143, no stack dump).

    pycolmap installs glog's failure handler for SIGTERM when it is imported (it prints a
    C++ stack trace and aborts), so it is imported first and its handler replaced.
    """
    import signal

    try:
        import pycolmap  # noqa: F401
    except ImportError:  # pragma: no cover - a dependency; only its handler matters here
        pass
    signal.signal(signal.SIGTERM, _on_sigterm)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse ``argv`` and run the subcommand; returns the exit status.

    Bad input (InputError) and OS errors on the files named (a full disk, a folder made
    read-only meanwhile) print one line and exit 2; Ctrl-C exits 130, SIGTERM 143.
    """
    args = build_parser().parse_args(argv)
    if threading_main():
        _install_signal_handlers()
    try:
        return int(args._run(args) or 0)
    except InputError as e:
        print(f"gsffs {args.command}: error: {e}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        print(f"gsffs {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt as e:
        print(
            f"gsffs {args.command}: {'terminated' if isinstance(e, Terminated) else 'interrupted'}"
            "; files already written are complete",
            file=sys.stderr,
        )
        return 143 if isinstance(e, Terminated) else 130


def threading_main() -> bool:
    """Signal handlers can only be set from the main thread (tests may call main elsewhere)."""
    import threading

    return threading.current_thread() is threading.main_thread()


# ---- argument types ------------------------------------------------------------------------


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def full_model(path: str, command: str):
    """The full scene model at ``path``; a private scene is refused in this command's words."""
    from gsffs.model.scene_file import PrivateScene, load_model

    model = load_model(path)
    if isinstance(model, PrivateScene):
        raise InputError(
            f"this is a private scene (geometry and labels only): {command} needs the full "
            "model (a run folder or its model/scene.safetensors)",
            model.path,
        )
    return model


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
        "--downscale",
        type=positive_float,
        default=1.0,
        help="working resolution = native / F (default 1)",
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
    p.add_argument(
        "--downscale", type=positive_float, default=None, help="working resolution = native / F"
    )
    p.add_argument("--config", default=None, help="YAML file of config overrides")
    _add_set_option(p, "override one config field, e.g. --set geometry.iterations=500")
    p.add_argument("--resume", action="store_true", help="continue from RUN's last checkpoint")
    p.add_argument(
        "--force", action="store_true", help="start over in a run folder that holds a run"
    )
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
    from gsffs.outputs import check_output_folder
    from gsffs.train.trainer import Trainer, TrainingError

    cfg = resolve_train_config(args)
    check_output_folder(args.out, inputs=[args.data, args.init], what="run folder")
    made = [
        p
        for p in (Path(args.out) / "checkpoints" / "latest.safetensors",
                  Path(args.out) / "model" / "scene.safetensors")
        if p.is_file()
    ]  # fmt: skip
    if made and not (args.resume or args.force or args.stage == "features"):
        raise InputError(
            f"the run folder holds a run ({made[0].relative_to(args.out)}): --resume continues "
            "it, --force starts over and overwrites it",
            args.out,
        )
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


def _add_model_downscale_option(p: argparse.ArgumentParser) -> None:
    """--downscale for commands that read a trained model: its own resolution by default."""
    p.add_argument(
        "--downscale",
        type=positive_float,
        default=None,
        help="working resolution (default: the model's)",
    )


def _model_data_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="run folder or its model/scene.safetensors")
    p.add_argument("--data", required=True, help="scene folder or file")
    _add_format_option(p)
    p.add_argument("--split", default="query", help="which split (default: query)")
    _add_model_downscale_option(p)


def _load_model_and_scene(args: argparse.Namespace):
    from gsffs.data import load_scene

    model = full_model(args.model, f"gsffs {args.command}")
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
    from gsffs.outputs import check_output_folder
    from gsffs.train.nvs import render_split

    check_output_folder(args.out, inputs=[args.model, args.data])
    model, scene, indices = _load_model_and_scene(args)
    written = render_split(model, scene, indices, args.out)
    print(f"wrote {len(set(written))} images for {len(indices)} views to {args.out}")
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
    from gsffs.atomic import FIGURE_FORMATS, write_json_atomic
    from gsffs.data import load_scene
    from gsffs.geometry import read_poses
    from gsffs.localize.evaluate import (
        evaluate_poses,
        markdown_table,
        match_names,
        plot_cumulative,
    )
    from gsffs.outputs import check_output_file

    inputs = [args.poses, args.data]
    if args.json:
        check_output_file(args.json, inputs, what="JSON report")
    if args.plot:
        check_output_file(args.plot, inputs, what="plot")
        if Path(args.plot).suffix.lower().lstrip(".") not in FIGURE_FORMATS:
            raise InputError(f"the plot's suffix names no format of {FIGURE_FORMATS}", args.plot)
    scene = load_scene(args.data, format=args.format)
    indices = scene.split(args.split)
    if not indices:
        raise InputError(f"the scene has no images in split {args.split!r}", args.data)
    gt = {scene.names[i]: scene.w2c[i] for i in indices}
    est, notes = match_names(read_poses(args.poses), list(gt), args.poses)
    for note in notes:
        print(f"gsffs evaluate: note: {args.poses}: {note}", file=sys.stderr)
    metric = bool(scene.source.get("metric", False))
    report = evaluate_poses(est, gt, metric, scene.scale_facts()["median_camera_distance"])
    report["poses"] = str(args.poses)
    report["notes"] = notes
    name = args.name or Path(args.poses).stem
    print(markdown_table({name: report}))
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
    p.add_argument(
        "--data",
        default=None,
        help="scene with the query (and mapping) images; not needed with --query-labels and a "
        "private scene that holds its mapping views",
    )
    _add_format_option(p)
    p.add_argument("--split", default="query", help="queries: the images of this split")
    p.add_argument("--images", default=None, metavar="LIST", help="or: a file of image names")
    p.add_argument(
        "--query-labels",
        default=None,
        metavar="DIR",
        help="privacy mode: localize the label files in DIR (from gsffs query-labels: what a "
        "client sends) instead of query images",
    )
    from gsffs.localize.config import LOCALIZE_PROFILES, MODES

    p.add_argument(
        "--mode", default=None, choices=MODES, help="default: feature (privacy with --query-labels)"
    )
    p.add_argument(
        "--nets",
        default=None,
        metavar="FILE",
        help="privacy mode with a private scene and query images: its query-side nets (default: "
        "NAME.nets.safetensors beside the private scene NAME.safetensors)",
    )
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
    _add_model_downscale_option(p)
    p.add_argument("--out", required=True, help="pose file to write (timing JSON goes beside it)")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="parallel processes (threads divided), or Ray replicas with --engine ray",
    )
    p.add_argument(
        "--engine",
        default="processes",
        choices=("processes", "ray"),
        help="how --workers run: local processes (default), or the service's Ray Serve "
        "replicas (privacy mode; labels computed here, poses refined by the replicas)",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="RAY",
        help="with --engine ray: join this Ray cluster (default: a local Ray instance)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the queries an earlier run with the same settings finished in --out",
    )
    p.add_argument("--quiet", action="store_true")


def _query_indices(scene, args) -> list[int]:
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

    from gsffs.atomic import write_json_atomic
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.data import load_scene
    from gsffs.geometry import read_poses, write_poses
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import (
        Localizer,
        initial_poses,
        localize_label_queries,
        localize_queries,
    )
    from gsffs.localize.retrieval import read_pairs
    from gsffs.model.query_nets import QueryNets, nets_path
    from gsffs.model.scene_file import PrivateScene, load_model
    from gsffs.outputs import check_output_file

    out = Path(args.out)
    init_file = out.with_name(out.stem + "_init.txt")
    json_file = out.with_suffix(".json")
    if len({out, init_file, json_file}) < 3:
        raise InputError("the pose file must not end in .json: the timing JSON goes beside it", out)
    inputs = [
        args.model,
        args.data,
        args.images,
        args.pairs,
        args.init_poses,
        args.query_labels,
        args.nets,
    ]
    for path, what in ((out, "pose file"), (init_file, "initial-pose file"), (json_file, "JSON")):
        check_output_file(path, inputs, what=what)
    mode = args.mode or ("privacy" if args.query_labels else "feature")
    if args.query_labels and mode != "privacy":
        raise InputError(f"label maps localize in privacy mode, not --mode {mode}")
    if args.query_labels and args.workers > 1:
        raise InputError("--workers does not apply to --query-labels (one process)")
    if args.engine == "ray" and (mode != "privacy" or args.query_labels):
        raise InputError(
            "--engine ray localizes query images in privacy mode (the replicas hold the "
            "private scene): give --mode privacy and --data, without --query-labels"
        )
    if args.address is not None and args.engine != "ray":
        raise InputError("--address joins a Ray cluster: it needs --engine ray")
    if args.data is None and not args.query_labels:
        raise InputError("give --data (the scene with the query images) or --query-labels")
    model = load_model(args.model)
    nets = None
    if args.nets is not None and not isinstance(model, PrivateScene):
        raise InputError("--nets goes with a private scene (a full model has its own nets)")
    if args.nets is not None and args.query_labels:
        raise InputError("--nets turns query images into labels: --query-labels needs none")
    if isinstance(model, PrivateScene) and not args.query_labels:
        nets = QueryNets.load(args.nets or nets_path(model.path))  # the client's part
    downscale = model.downscale if args.downscale is None else args.downscale
    scene = None
    if args.data is not None:
        scene = load_scene(args.data, format=args.format, downscale=downscale)
    if args.query_labels:
        label_files = _query_label_files(args.query_labels, scene)
        names = [q.name for q in label_files]
    else:
        queries = _query_indices(scene, args)
        names = [scene.names[i] for i in queries]
    cfg = apply_overrides(LOCALIZE_PROFILES[args.profile], parse_set_args(args.overrides))
    settings = {
        "mode": mode,
        "profile": args.profile,
        "config": dataclasses.asdict(cfg),
        "model": str(args.model),
        "data": str(args.data),
        "query_labels": str(args.query_labels),
        "nets": None if nets is None else str(nets.path),
    }
    poses: dict[str, object] = {}
    records: dict[str, dict] = {}
    if args.resume:
        poses, records = _finished_queries(out, json_file, settings)
    localizer = Localizer(model, scene, mode, cfg, nets=nets)
    pairs = init = None
    if args.pairs:
        if scene is None:
            raise InputError("a pairs file names mapping images: give --data too", args.pairs)
        mapping = [scene.names[i] for i in scene.split("mapping") or range(len(scene))]
        pairs = read_pairs(args.pairs, names, mapping)
    if args.init_poses:
        init = read_poses(args.init_poses)
    if args.query_labels:
        todo_labels = [q for q in label_files if q.name not in poses]
        label_starts = None
        if pairs is not None or init is not None:
            label_starts = {
                q.name: _label_starts(q.name, scene, pairs, init, args) for q in todo_labels
            }
        else:  # retrieval, recorded as the initial pose
            label_starts = {
                q.name: [localizer.views.w2c[j] for j in localizer.retrieve_labels(q, cfg.top_k)]
                for q in todo_labels
            }
        todo_names = [q.name for q in todo_labels]
        new_starts = {n: label_starts[n][0] for n in todo_names}
    else:
        todo = [i for i in queries if scene.names[i] not in poses]
        starts = initial_poses(localizer, todo, pairs, init)
        todo_names = [scene.names[i] for i in todo]
        new_starts = {scene.names[i]: starts[i][0] for i in todo}
    starts_first = {}
    if args.resume and init_file.is_file():
        starts_first = read_poses(init_file)
    starts_first.update(new_starts)

    def write_outputs() -> None:
        # Query order, finished ones only: every write leaves complete, consistent files.
        done = [n for n in names if n in poses]
        write_poses(out, {n: poses[n] for n in done})
        write_poses(init_file, {n: starts_first[n] for n in done if n in starts_first})
        write_json_atomic(
            json_file,
            {
                **settings,
                "workers": args.workers,
                "engine": args.engine,
                "initial_poses": str(init_file),
                "queries": [records[n] for n in done],
            },
        )

    def on_result(name: str, w2c, info: dict) -> None:
        poses[name], records[name] = w2c, info
        write_outputs()

    if len(todo_names) < len(names):
        print(
            f"[localize] resuming: {len(names) - len(todo_names)} of {len(names)} queries "
            f"already in {out}",
            file=sys.stderr,
        )
    try:
        if args.query_labels:
            localize_label_queries(
                localizer,
                todo_labels,
                label_starts,
                progress=not args.quiet,
                on_result=on_result,
            )
        elif args.engine == "ray":
            from gsffs.service.fanout import localize_queries_ray

            localize_queries_ray(
                localizer,
                todo,
                starts,
                replicas=args.workers,
                address=args.address,
                progress=not args.quiet,
                on_result=lambda i, w2c, info: on_result(scene.names[i], w2c, info),
            )
        else:
            localize_queries(
                localizer,
                todo,
                starts,
                args.workers,
                {
                    "model": str(args.model),
                    "nets": None if nets is None else str(nets.path),
                    "data": str(args.data),
                    "format": args.format,
                    "downscale": downscale,
                },
                progress=not args.quiet,
                on_result=lambda i, w2c, info: on_result(scene.names[i], w2c, info),
            )
    except KeyboardInterrupt:
        done = sum(n in poses for n in names)
        print(
            f"gsffs localize: stopped with {done} of {len(queries)} queries written to {out}; "
            "run the same command with --resume to finish",
            file=sys.stderr,
        )
        raise
    write_outputs()
    secs = [records[n]["seconds"] for n in names]
    print(
        f"localized {len(names)} queries ({mode}) in {sum(secs):.0f} s "
        f"({sum(secs) / max(len(secs), 1):.1f} s per query) -> {out}"
    )
    return 0


def _query_label_files(folder: str, scene) -> list:
    """The label files of a folder (``*.labels.safetensors``, recursively, in name order),
    each with its query's name and intrinsics (from the file, else from ``scene``)."""
    import dataclasses

    from gsffs.localize.query import load_query_labels

    root = Path(folder)
    if not root.is_dir():
        raise InputError("no such folder of query label files", root)
    files = sorted(root.rglob("*.labels.safetensors"))
    if not files:
        raise InputError("holds no query label files (*.labels.safetensors)", root)
    out, seen = [], {}
    for f in files:
        q = load_query_labels(f)
        name = q.name or str(f.relative_to(root))[: -len(".labels.safetensors")]
        if name in seen:
            raise InputError(f"query {name!r} is also in {seen[name]}", f)
        seen[name] = f
        camera = q.camera
        if camera is None:
            if scene is None or name not in scene.names:
                raise InputError(
                    "the label file holds no intrinsics; give --data with this query", f
                )
            camera = scene.cameras[scene.index(name)]
        out.append(dataclasses.replace(q, name=name, camera=camera))
    return out


def _label_starts(name: str, scene, pairs, init, args) -> list:
    if init is not None:
        if name not in init:
            raise InputError(
                f"the initial-pose file has no pose for query {name!r}", args.init_poses
            )
        return [init[name]]
    if name not in pairs:
        raise InputError(f"the pairs file has no database image for query {name!r}", args.pairs)
    return [scene.w2c[scene.index(n)] for n in pairs[name]]


def _finished_queries(out: Path, json_file: Path, settings: dict) -> tuple[dict, dict]:
    """The queries an earlier run wrote to ``out`` (and its JSON), if its settings match."""
    from gsffs.geometry import read_poses

    if not (out.is_file() and json_file.is_file()):
        return {}, {}
    try:
        earlier = json.loads(json_file.read_text())
        records = {r["name"]: r for r in earlier["queries"]}
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError("cannot resume: not a localization record of gsffs", json_file) from None
    changed = [k for k, v in settings.items() if json.loads(json.dumps(v)) != earlier.get(k)]
    if changed:
        raise InputError(
            f"cannot resume: the earlier run used other settings ({', '.join(changed)}); "
            "drop --resume to start over",
            json_file,
        )
    poses = read_poses(out)
    return {n: poses[n] for n in records if n in poses}, {
        n: r for n, r in records.items() if n in poses
    }


def _query_labels_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        required=True,
        help="the scene's query nets (NAME.nets.safetensors from gsffs export-private), its "
        "private scene (the nets file beside it is read), a run folder or scene file",
    )
    p.add_argument("--data", required=True, help="scene with the query images")
    _add_format_option(p)
    p.add_argument("--split", default="query", help="queries: the images of this split")
    p.add_argument("--images", default=None, metavar="LIST", help="or: a file of image names")
    _add_model_downscale_option(p)
    p.add_argument("--out", required=True, help="folder for one label file per query")


@command(
    "query-labels",
    "the label maps a privacy client sends: the scene's query-side nets on each query image",
    _query_labels_arguments,
)
def query_labels_cmd(args: argparse.Namespace) -> int:
    from gsffs.data import load_scene
    from gsffs.localize.query import query_labels, save_query_labels
    from gsffs.model.scene_file import load_query_nets
    from gsffs.outputs import check_output_folder
    from gsffs.train.nvs import output_stems

    check_output_folder(args.out, inputs=[args.model, args.data, args.images])
    nets = load_query_nets(args.model)
    downscale = nets.downscale if args.downscale is None else args.downscale
    scene = load_scene(args.data, format=args.format, downscale=downscale)
    queries = _query_indices(scene, args)
    stems = output_stems([scene.names[i] for i in queries])
    for i in queries:
        path = Path(args.out) / f"{stems[scene.names[i]]}.labels.safetensors"
        image, cam = scene.load_image(i), scene.cameras[i]
        mask = scene.load_mask(i) if scene.has_masks else None  # masked pixels: IGNORE_LABEL
        q = query_labels(nets.encoders, image, cam, scene.names[i], nets.levels, mask)
        save_query_labels(path, q)
    print(f"wrote the label maps of {len(queries)} queries to {args.out}")
    return 0


def _export_private_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="run folder or its model/scene.safetensors")
    p.add_argument(
        "--out",
        required=True,
        help="private scene file to write (NAME.safetensors: geometry and labels, what a server "
        "keeps); its query-side nets, what clients run, go to NAME.nets.safetensors",
    )
    p.add_argument(
        "--nets", default=None, metavar="FILE", help="write the query-side nets here instead"
    )
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.add_argument(
        "--data",
        default=None,
        help="the scene it was trained on, whose mapping cameras (poses and intrinsics, no "
        "image) the private scene stores so that localization needs no data folder (default: "
        "the folder the model records)",
    )
    _add_format_option(p)
    p.add_argument(
        "--no-views", action="store_true", help="store no mapping cameras (geometry and labels)"
    )
    p.add_argument(
        "--levels",
        nargs="+",
        default=None,
        choices=["coarse", "fine"],
        help="keep the labels of these levels only (default: all; localization then uses "
        "those alone, and the file leaks less: see the privacy audit's private_levels)",
    )


@command(
    "export-private",
    "write the privacy-preserving scene: geometry + labels only",
    _export_private_arguments,
)
def export_private_cmd(args: argparse.Namespace) -> int:
    from gsffs.data import load_scene
    from gsffs.model.query_nets import nets_path
    from gsffs.model.scene_file import MapViews, export_private, resolve_model_path
    from gsffs.outputs import check_output_file

    nets = Path(args.nets) if args.nets else nets_path(args.out)
    inputs = [resolve_model_path(args.model)]
    check_output_file(args.out, inputs=inputs, force=args.force, what="private scene")
    check_output_file(nets, inputs=[*inputs, Path(args.out)], force=args.force, what="nets file")
    for path in (Path(args.out), nets):
        if path.suffix != ".safetensors":
            raise InputError("a scene file must end in .safetensors", path)
    model = full_model(args.model, "gsffs export-private")
    views = None
    if not args.no_views:
        data = args.data or model.meta.get("data")
        if not data or data == "None" or not Path(data).exists():
            raise InputError(
                f"the model's training data {data!r} is not here: give --data (the mapping "
                "cameras go into the private scene) or --no-views",
                args.model,
            )
        views = MapViews.from_scene(load_scene(data, format=args.format, downscale=model.downscale))
    report = export_private(model, args.out, views, args.levels, nets)
    mib = 1024 * 1024
    print(
        f"private scene -> {args.out}: {report['num_gaussians']} Gaussians, "
        f"{report['private_scene_bytes'] / mib:.2f} MiB (geometry + labels "
        f"{report['private_geometry_and_labels_bytes'] / mib:.2f} MiB, mapping cameras "
        f"{report['view_bytes'] / mib:.3f} MiB); full scene "
        f"{report['full_scene_bytes'] / mib:.2f} MiB\n"
        f"query-side nets (for the clients, not the server) -> {nets}: "
        f"{report['nets_bytes'] / mib:.2f} MiB"
    )
    return 0


# ---- privacy-audit -------------------------------------------------------------------------


def _privacy_audit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--train-scenes",
        nargs="+",
        default=[],
        metavar="RUN",
        help="trained runs whose images the attacker owns (omit the scene options to generate "
        "the embedded room family: a corpus of varied rooms and trained held-out rooms)",
    )
    p.add_argument(
        "--corpus",
        nargs="+",
        default=[],
        metavar="DATA",
        help="scene folders whose images the attacker owns (no training needed)",
    )
    p.add_argument(
        "--eval-scene",
        nargs="+",
        default=None,
        metavar="RUN",
        help="the held-out runs the attack is scored on (one alone, or one also among "
        "--train-scenes: its views are split into two disjoint parts by camera position)",
    )
    p.add_argument(
        "--data",
        default=None,
        help="the eval run's scene, if it is no longer where the run recorded it",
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
    from gsffs.audit.config import AUDIT_PROFILES
    from gsffs.audit.family import build_family
    from gsffs.audit.inputs import check_kinds
    from gsffs.audit.protocol import run_audit
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.outputs import check_output_folder

    cfg = apply_overrides(AUDIT_PROFILES[args.profile], parse_set_args(args.overrides))
    check_kinds(list(cfg.kinds))  # before the family's training, not after it
    train, evaluate, corpus = list(args.train_scenes), args.eval_scene, list(args.corpus)
    if evaluate is None and (train or corpus):
        raise InputError("--train-scenes and --corpus need --eval-scene (the held-out runs)")
    if evaluate is None and args.data:
        raise InputError("--data names the scene of --eval-scene; give --eval-scene too")
    for folder in corpus:
        if not Path(folder).exists():
            raise InputError("corpus scene not found", folder)
    check_output_folder(args.out, inputs=[*train, *(evaluate or []), *corpus, args.data])
    if evaluate is None:
        corpus, evaluate = build_family(
            Path(args.out) / "scenes", cfg.family, cfg.n_threads, progress=not args.quiet
        )
    report = run_audit(
        train, evaluate, args.out, cfg, not args.quiet, eval_data=args.data, corpus=corpus
    )
    for kind, r in report["summary"].items():
        print(
            f"{kind:<13} PSNR {r['psnr']:6.2f} dB ({r['above_constant_db']:+.2f} over the "
            f"constant image)  SSIM {r['ssim']:.3f}  LPIPS null"
        )
    gate = report["gate"]["passed"]
    print(f"attack gate: {'-' if gate is None else 'passed' if gate else 'FAILED (too weak)'}")
    print(f"storage check: {'ok' if report['storage_ok'] else 'FAILED'} -> {args.out}/audit.md")
    return 0 if report["storage_ok"] else 1


# ---- serve / query -------------------------------------------------------------------------


def _serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", required=True, help="folder of private scene files (id = stem)")
    p.add_argument("--tokens", required=True, help="JSON file {scene id: bearer token}")
    p.add_argument("--host", default="127.0.0.1", help="listen address (default: 127.0.0.1)")
    p.add_argument("--port", type=positive_int, default=8000, help="HTTP port (default: 8000)")
    p.add_argument(
        "--replicas", type=positive_int, default=1, help="localizer replicas (default: 1)"
    )
    p.add_argument(
        "--max-replicas",
        type=positive_int,
        default=None,
        help="autoscale between --replicas and this many, by load",
    )
    p.add_argument(
        "--address", default=None, metavar="RAY", help="join this Ray cluster (default: local)"
    )
    p.add_argument(
        "--threads", type=positive_int, default=1, help="threads per replica (default: 1)"
    )
    p.add_argument(
        "--num-cpus", type=positive_int, default=None, help="CPUs of the local Ray instance"
    )
    from gsffs.localize.config import LOCALIZE_PROFILES

    p.add_argument(
        "--profile",
        default="cpu",
        choices=list(LOCALIZE_PROFILES),
        help="refinement schedule (default: cpu)",
    )
    _add_set_option(p, "override a refinement setting, e.g. --set fine_steps=60")
    p.add_argument(
        "--max-request-mib",
        type=positive_float,
        default=8.0,
        help="larger requests are refused with 413 (default: 8)",
    )
    p.add_argument("--text-logs", action="store_true", help="Serve's logs as text, not JSON")


@command(
    "serve",
    "serve privacy localization over HTTP on Ray Serve: private scenes, clients send labels",
    _serve_arguments,
)
def serve(args: argparse.Namespace) -> int:
    from gsffs.configs import parse_set_args
    from gsffs.service.config import ServeConfig
    from gsffs.service.server import serve_forever

    cfg = ServeConfig(
        scenes=Path(args.scenes),
        tokens=Path(args.tokens),
        host=args.host,
        port=args.port,
        address=args.address,
        replicas=args.replicas,
        max_replicas=args.max_replicas,
        threads=args.threads,
        num_cpus=args.num_cpus,
        profile=args.profile,
        overrides=parse_set_args(args.overrides),
        max_request_bytes=int(args.max_request_mib * 1024 * 1024),
        json_logs=not args.text_logs,
    )
    serve_forever(cfg)
    return 0


def _camera_option(text: str) -> tuple[float, float, float, float]:
    """argparse type: fx,fy,cx,cy (pixels, at the images' size on disk)."""
    import math

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected fx,fy,cx,cy (4 numbers > 0), got {text!r}")
    return values


def _query_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", required=True, metavar="URL", help="e.g. http://127.0.0.1:8000")
    p.add_argument("--scene", required=True, metavar="ID", help="the scene's id on the server")
    p.add_argument("--token", default=None, help="the scene's bearer token (default: $GSFFS_TOKEN)")
    p.add_argument("--out", required=True, help="pose file to write (hloc, world-to-camera)")
    p.add_argument(
        "images",
        nargs="*",
        metavar="IMAGES",
        help="image files (with --camera), or image names of --data (default: its split)",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", default=None, help="scene folder: names and intrinsics from it")
    src.add_argument(
        "--camera",
        type=_camera_option,
        default=None,
        metavar="FX,FY,CX,CY",
        help="pinhole intrinsics of the IMAGES at their size on disk (undistorted images)",
    )
    _add_format_option(p)
    p.add_argument("--split", default="query", help="with --data: the images of this split")
    p.add_argument("--init-poses", default=None, help="initial poses (hloc pose file)")
    p.add_argument(
        "--cache", default=None, metavar="DIR", help="client nets cache (default: ~/.cache/gsffs)"
    )
    p.add_argument(
        "--jobs", type=positive_int, default=1, help="queries in flight at once (default: 1)"
    )
    p.add_argument(
        "--retries", type=positive_int, default=8, help="tries per request on 503 (default: 8)"
    )
    p.add_argument("--quiet", action="store_true")


@command(
    "query",
    "localize images through a gsffs server: label maps computed here, the image never sent",
    _query_arguments,
)
def query(args: argparse.Namespace) -> int:
    import os

    from gsffs.client import RetryPolicy, ServiceClient, ServiceError, images_scene
    from gsffs.client import localize_images as localize_through
    from gsffs.geometry import read_poses
    from gsffs.outputs import check_output_file

    check_output_file(args.out, [args.data, args.init_poses, *args.images], what="pose file")
    token = args.token or os.environ.get("GSFFS_TOKEN", "")
    client = ServiceClient(
        args.server, args.scene, token, args.cache, RetryPolicy(attempts=args.retries)
    )
    try:
        nets = client.nets()
        if args.data is not None:
            from gsffs.data import load_scene

            scene = load_scene(args.data, format=args.format, downscale=nets.downscale)
            indices = [scene.index(n) for n in args.images] or scene.split(args.split)
            if not indices:
                raise InputError(f"the scene has no images in split {args.split!r}", args.data)
        else:
            scene = images_scene(args.images, args.camera, nets.downscale)
            indices = list(range(len(scene)))
        init = read_poses(args.init_poses) if args.init_poses else None
        poses, records = localize_through(
            client, scene, indices, args.out, init, args.jobs, progress=not args.quiet
        )
    except ServiceError as e:
        print(f"gsffs query: error: {e}", file=sys.stderr)
        return EXIT_INPUT_ERROR if 400 <= e.status < 500 else 1
    secs = [r["timing"]["server_s"] for r in records]
    print(
        f"localized {len(poses)} images through {args.server} (scene {args.scene}), "
        f"{sum(secs) / max(len(secs), 1):.2f} s per query on the server -> {args.out}"
    )
    return 0


# ---- demo ----------------------------------------------------------------------------------


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="gsffs_demo", help="output folder (default: ./gsffs_demo)")
    p.add_argument("--quick", action="store_true", help="a smaller, faster run (a smoke test)")
    p.add_argument("--seed", type=int, default=0, help="scene and training seed")
    p.add_argument("--quiet", action="store_true")


@command("demo", "the whole pipeline on the embedded room scene (no download)", _demo_arguments)
def demo(args: argparse.Namespace) -> int:
    from gsffs.demo import run_demo
    from gsffs.outputs import check_output_folder

    check_output_folder(args.out)
    run_demo(args.out, quick=args.quick, seed=args.seed, progress=not args.quiet)
    return 0


def _warm_up_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true")


@command(
    "warm-up",
    "compile the CPU kernels once (numba caches them; setup.sh runs this)",
    _warm_up_arguments,
)
def warm_up(args: argparse.Namespace) -> int:
    from gsffs.demo import warm_up as run_warm_up

    run_warm_up(progress=not args.quiet)
    return 0


# ---- view ----------------------------------------------------------------------------------


def _view_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model", required=True, help="run folder, scene.safetensors, or a private scene"
    )
    p.add_argument(
        "--data", default=None, help="the scene: mapping cameras, and the truth for --poses"
    )
    _add_format_option(p)
    p.add_argument("--split", default="query", help="the pose files' images (default: query)")
    p.add_argument(
        "--poses",
        nargs="+",
        default=[],
        metavar="P.txt",
        help="estimated poses (hloc format), each in its own colour; needs --data",
    )
    _add_model_downscale_option(p)
    p.add_argument("--host", default="127.0.0.1", help="address (default: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="default: 8080; 0 picks a free one")
    p.add_argument(
        "--screenshot",
        default=None,
        metavar="PNG",
        help="open the page in headless Chromium, save it as PNG and exit",
    )


@command(
    "view",
    "a web viewer (viser) of the splats, labels, cameras and localized poses",
    _view_arguments,
)
def view(args: argparse.Namespace) -> int:
    from gsffs.outputs import check_output_file
    from gsffs.viewer import ViewerConfig, start_viewer
    from gsffs.viewer.server import save_screenshot

    if args.screenshot:
        inputs = [args.model, args.data, *args.poses]
        check_output_file(args.screenshot, inputs, what="screenshot")
        if Path(args.screenshot).suffix.lower() != ".png":
            raise InputError("the screenshot must be a .png file", args.screenshot)
    cfg = ViewerConfig(
        model=args.model,
        data=args.data,
        poses=tuple(args.poses),
        format=args.format,
        split=args.split,
        downscale=args.downscale,
        host=args.host,
        port=args.port,
    )
    with start_viewer(cfg) as viewer:
        if args.screenshot:
            save_screenshot(viewer, args.screenshot, show_query=True)
            print(f"screenshot of {viewer.url} -> {args.screenshot}")
            return 0
        print(f"gsffs view: serving {viewer.url} (Ctrl-C stops it)", flush=True)
        viewer.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
