"""Feature-field benchmark (issue: Gaussian Splatting Feature Fields).

Runs the joint phase (feature field + encoders, cpu profile) on a scene (default
../shared/data/fox at 1/8 resolution, 135x240) starting from a finished geometry run, in a
child process so its peak memory (VmHWM) is its own, and reports: wall time of the joint
phase, the per-iteration time split (render / encoders / MVR / losses / backward / update),
peak memory, Gaussian count, and on the query views the 2D/3D feature agreement (mean cosine
of rendered vs extracted features) and the label agreement (argmax S2D == argmax S3D) at both
levels. Writes JSON + a markdown table, and feature / segmentation strips
[image | F2D | F3D | S2D | S3D] of a few query views as PNG.

    python benchmarks/features.py --init GEOMETRY_RUN [--data PATH] [--downscale 8]
        [--out RUN] [--json OUT] [--set KEY=VALUE ...] [--quick]

Without --init the geometry phase is trained first (cpu profile) and reported apart.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from common import peak_rss_mib

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "fox"
SECTIONS = ("render", "encoders", "mvr", "losses", "backward", "update")


def run_joint(args: argparse.Namespace) -> dict:
    """Train (geometry if needed, then) the joint phase here and measure it (child process)."""
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.data import load_scene
    from gsffs.model.scene_file import SceneModel
    from gsffs.train.config import TRAIN_PROFILES
    from gsffs.train.inspect import agreement, save_inspection
    from gsffs.train.trainer import Trainer

    cfg = TRAIN_PROFILES["cpu"]
    cfg = apply_overrides(
        cfg, {"image_downscale": args.downscale, **parse_set_args(args.overrides)}
    )
    scene = load_scene(args.data, downscale=args.downscale)
    trainer = Trainer(scene, cfg, args.out)
    geometry_seconds = None
    if args.init is None:
        t0 = time.perf_counter()
        trainer.train(until=cfg.geometry.iterations, progress=True)
        geometry_seconds = time.perf_counter() - t0
        trainer = Trainer(scene, cfg, args.out)  # a fresh process state, as --stage features
    trainer.start_from_geometry(args.init)
    t0 = time.perf_counter()
    result = trainer.train(until=cfg.total_iterations, resume=True, progress=True)
    joint_seconds = time.perf_counter() - t0
    joint_iterations = cfg.total_iterations - cfg.geometry.iterations
    model = SceneModel.load(args.out)
    queries = scene.split("query") or scene.split("mapping")
    agree = agreement(model, scene, queries)
    renders = []
    render_dir = Path(args.renders)
    for i in queries[: args.num_renders]:
        renders += [str(p) for p in save_inspection(model, scene, i, render_dir)]
    per_iteration = {
        k: 1000 * result["section_seconds"].get(k, 0.0) / max(joint_iterations, 1) for k in SECTIONS
    }
    return {
        "joint_iterations": joint_iterations,
        "joint_seconds": joint_seconds,
        "geometry_seconds": geometry_seconds,
        "ms_per_iteration": 1000 * joint_seconds / max(joint_iterations, 1),
        "ms_per_iteration_split": per_iteration,
        "gaussians": result["gaussians"],
        "peak_rss_mib": peak_rss_mib(),
        "agreement": agree,
        "renders": renders,
        "resolution": f"{scene.cameras[0].width}x{scene.cameras[0].height}",
        "num_query": len(queries),
        "config": {
            "num_classes": cfg.features.num_classes,
            "total_iterations": cfg.total_iterations,
            "geometry_iterations": cfg.geometry.iterations,
        },
    }


def markdown(report: dict) -> str:
    r = report["result"]
    split = r["ms_per_iteration_split"]
    a = r["agreement"]
    lines = [
        f"Feature-field benchmark: {report['data']} at 1/{report['downscale']:g} "
        f"({r['resolution']}), cpu profile, joint phase of {r['joint_iterations']} iterations "
        f"from {report['init'] or 'a geometry phase trained here'}; agreement on "
        f"{r['num_query']} query views.",
        "",
        "| joint phase (min) | ms / iteration | Gaussians | peak RSS (MiB) |",
        "| --- | --- | --- | --- |",
        f"| {r['joint_seconds'] / 60:.1f} | {r['ms_per_iteration']:.0f} | {r['gaussians']} | "
        f"{r['peak_rss_mib']:.0f} |",
        "",
        "Time split per iteration (ms): " + ", ".join(f"{k} {split[k]:.0f}" for k in SECTIONS),
        "",
        "| level | cosine(F3D, F2D) | label agreement S2D vs S3D |",
        "| --- | --- | --- |",
    ]
    for lv in ("coarse", "fine"):
        if f"{lv}_cosine" in a:
            lines.append(
                f"| {lv} | {a[f'{lv}_cosine']:.3f} | {100 * a[f'{lv}_label_agreement']:.1f}% |"
            )
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument("--downscale", type=float, default=8.0)
    ap.add_argument("--init", default=None, help="a finished geometry run to start from")
    ap.add_argument("--out", default="/tmp/gsffs_bench_features", help="the joint run's folder")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "features.json"))
    ap.add_argument("--renders", default=None, help="strip PNGs (default: beside the JSON)")
    ap.add_argument("--num-renders", type=int, default=3)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--quick", action="store_true", help="a tiny schedule, for a smoke test")
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    out_json = Path(args.json)
    if args.renders is None:
        args.renders = str(out_json.with_suffix("")) + "_renders"
    if args.quick:
        args.overrides = ["geometry.iterations=60", "total_iterations=100", *args.overrides]
    if args._child:
        print("RESULT " + json.dumps(run_joint(args)))
        return 0
    cmd = [sys.executable, __file__, "--_child", "--data", args.data, "--out", args.out]
    cmd += ["--downscale", str(args.downscale), "--renders", args.renders]
    cmd += ["--num-renders", str(args.num_renders), "--json", args.json]
    if args.init:
        cmd += ["--init", args.init]
    for o in args.overrides:
        cmd += ["--set", o]
    proc = subprocess.run(cmd, text=True, stdout=subprocess.PIPE)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        print(proc.stdout)
        raise SystemExit(f"the joint run failed (exit {proc.returncode})")
    report = {
        "data": os.path.relpath(args.data, ROOT),  # as the repository sees it
        "command": " ".join(["python", "benchmarks/features.py", *sys.argv[1:]]),
        "downscale": args.downscale,
        "init": args.init,
        "profile": "cpu",
        "overrides": args.overrides,
        "result": json.loads(line[len("RESULT ") :]),
    }
    from gsffs.atomic import write_json_atomic, write_text_atomic

    write_json_atomic(out_json, report)
    table = markdown(report)
    write_text_atomic(out_json.with_suffix(".md"), table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
