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


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    """--data / --format / --downscale, shared by every subcommand that reads a scene."""
    p.add_argument("--data", required=True, help="scene folder or file")
    p.add_argument(
        "--format", default="auto", help="auto, colmap, nerf, 7scenes or cambridge (default: auto)"
    )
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
        f"camera dist: {sc['median_camera_distance']:.4g} (median, to the {sc['centre_from']})",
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


if __name__ == "__main__":
    sys.exit(main())
