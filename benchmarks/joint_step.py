"""Joint-step time split on fox: the dense step against the sparse one (features.sparse_step).

Builds the Gaussians with a short geometry phase on a scene (default ../shared/data/fox at
1/8 resolution, 135x240, cpu profile) that only densifies: every 10 iterations from 10 on,
with the view-space gradient threshold lowered to 5e-5, up to ``--gaussians`` (70k, the
count of a finished fox run). That reaches the count in ~60 iterations; the Gaussians are
not a trained scene (their sizes and opacities are early ones), which matters for how many
a view sees and how many plane texels a step reads, so both are reported. Then two
trainers enter the joint phase from that checkpoint, one per path, and take steps in
alternation (the machine is shared and noisy); per step the trainer's section timer gives
render / encoders / mvr / losses / backward / update (render includes the per-Gaussian
encoding, update the optimisers). Medians over the timed steps.

    python benchmarks/joint_step.py [--threads 2] [--steps 10] [--json results/joint_step.json]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import time
from pathlib import Path

from common import FOX, write_report

from gsffs.threads import set_threads

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
SECTIONS = ("render", "encoders", "mvr", "losses", "backward", "update")


def _config(args: argparse.Namespace, **extra):
    from gsffs.configs import apply_overrides
    from gsffs.train.config import TRAIN_PROFILES

    it = args.geometry_iterations
    return apply_overrides(
        TRAIN_PROFILES["cpu"],
        {
            "image_downscale": args.downscale,
            "n_threads": args.threads,
            "geometry.iterations": it,
            "total_iterations": it + 1000,
            "geometry.downscale_until": 0,
            "geometry.densify_from": 10,
            "geometry.densify_interval": 10,
            "geometry.densify_interval_late": 10,
            "geometry.densify_until": it,
            "geometry.regularize_from": it // 2,
            "geometry.opacity_reset_interval": 100_000,
            "geometry.densify.grad_threshold": 5e-5,
            "geometry.densify.max_gaussians": args.gaussians,
            "preview_interval": 0,
            "checkpoint_interval": 100_000,
            **extra,
        },
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(FOX))
    ap.add_argument("--downscale", type=float, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--gaussians", type=int, default=70_000)
    ap.add_argument("--geometry-iterations", type=int, default=100)
    ap.add_argument("--steps", type=int, default=10, help="timed joint steps per path")
    ap.add_argument("--warmup", type=int, default=2, help="untimed joint steps per path")
    ap.add_argument("--work", default="/tmp/gsffs_bench_joint_step")
    ap.add_argument("--json", default=str(RESULTS / "joint_step.json"))
    args = ap.parse_args(argv)
    set_threads(args.threads)

    from gsffs.data import load_scene
    from gsffs.train.trainer import Trainer

    scene = load_scene(args.data, downscale=args.downscale)
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    t0 = time.perf_counter()
    geometry = Trainer(scene, _config(args), work / "geometry")
    geometry.train(until=args.geometry_iterations, progress=False)
    geometry_seconds = time.perf_counter() - t0
    n_gaussians = len(geometry.model)

    trainers = {}
    for path, sparse in (("dense", False), ("sparse", True)):
        run = work / path
        (run / "checkpoints").mkdir(parents=True)
        shutil.copy(geometry.checkpoint_path, run / "checkpoints")
        tr = Trainer(scene, _config(args, **{"features.sparse_step": sparse}), run)
        tr.load_checkpoint()
        for _ in range(args.warmup):  # numba compiles, prototypes, first Adam state
            tr.step()
        trainers[path] = tr
    per_step = {path: [] for path in trainers}
    visible, texels = [], {}
    for _ in range(args.steps):
        for path, tr in trainers.items():
            before = dict(tr.section_seconds)
            t = time.perf_counter()
            tr.step()
            total = time.perf_counter() - t
            split = {k: 1e3 * (tr.section_seconds[k] - before.get(k, 0.0)) for k in SECTIONS}
            per_step[path].append({"total": 1e3 * total, **split})
            if path == "sparse":
                visible.append(float(tr.joint._visible.float().mean()))
                for lv, (mask, _) in tr.joint._updated.items():
                    texels.setdefault(lv, []).append(float(mask.mean()))
    medians = {
        path: {k: statistics.median(s[k] for s in steps) for k in ("total", *SECTIONS)}
        for path, steps in per_step.items()
    }
    report = {
        "data": os.path.relpath(Path(args.data).resolve(), ROOT),  # repo-relative
        "downscale": args.downscale,
        "resolution": f"{scene.cameras[0].width}x{scene.cameras[0].height}",
        "threads": args.threads,
        "gaussians": n_gaussians,
        "geometry_iterations": args.geometry_iterations,
        "geometry_seconds": geometry_seconds,
        "steps": args.steps,
        "median_ms": medians,
        "per_step_ms": per_step,
        "visible_share_median": statistics.median(visible),
        "updated_texel_share_median": {lv: statistics.median(v) for lv, v in texels.items()},
        "command": "python benchmarks/joint_step.py "
        + f"--threads {args.threads} --steps {args.steps}",
    }
    lines = [
        f"Joint step on {report['data']} at 1/{args.downscale:g} ({report['resolution']}), "
        f"{n_gaussians} Gaussians (densify-only geometry phase of {args.geometry_iterations} "
        f"iterations), {args.threads} threads, median of {args.steps} alternating steps per "
        "path (ms).",
        "",
        "| path | total | " + " | ".join(SECTIONS) + " |",
        "| --- | --- | " + " | ".join("---" for _ in SECTIONS) + " |",
    ]
    for path, m in medians.items():
        lines.append(
            f"| {path} | {m['total']:.0f} | " + " | ".join(f"{m[k]:.0f}" for k in SECTIONS) + " |"
        )
    shares = ", ".join(
        f"{lv} {100 * v:.0f} %" for lv, v in report["updated_texel_share_median"].items()
    )
    lines += [
        "",
        f"Visible Gaussians per step (union of the step's views): "
        f"{100 * report['visible_share_median']:.0f} %; plane texels updated per step: {shares}.",
        "",
        f"Command: `{report['command']}`",
    ]
    write_report(args.json, report, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
