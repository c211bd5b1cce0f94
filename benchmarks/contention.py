"""Steady under load: the render quick point and a joint training step, alone and with one busy
single-threaded process beside them, on all the cores the job asks for.

A laptop always runs something else. Losing one of two cores to another process should cost
about 2x; more than that is time the job's threads spend waiting for each other while one
is descheduled. Each figure is the median of repeated timings; "alone" and "busy" blocks
alternate (twice each) in one process so the ratio survives a noisy machine. ``--chunksize``
runs the whole comparison once per numba parallel chunk size (0 = numba's default static
split of a parallel loop into one block per thread; n > 0 = blocks of n iterations handed
out as threads become free).

    python benchmarks/contention.py [--threads 2] [--chunksize 0 1 4] \\
        [--json benchmarks/results/contention.json]

Beside the busy process each figure is timed twice: at the threads asked for, and at as many
threads as there are free cores (``gsffs.threads.adapt_threads``).

The joint step is the quick demo's (``room-quick`` profile on the generated quick room): its
geometry phase is trained first (a minute or so), then joint steps are timed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

from common import median_ms, write_report
from render import QUICK, calibrate_scale, make_scene, matmul_gflops

from gsffs.threads import adapt_threads, set_threads

ROOT = Path(__file__).resolve().parents[1]
BUSY = "while True: pass"  # one single-threaded process that never sleeps


def render_step():
    """fwd+bwd of the render quick point (30k Gaussians, 320x240, C=50)."""
    import torch

    from gsffs.render import rasterize

    n, width, height, n_ch = QUICK
    (means, quats, scales, opac, channels), cam = make_scene(
        n, n_ch, width, height, calibrate_scale()
    )
    weights = torch.randn(height, width, n_ch, generator=torch.Generator().manual_seed(1))

    def step() -> None:
        leaves = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, channels)]
        out = rasterize(*leaves, torch.eye(4), cam)
        (out.render * weights).sum().backward()

    return step


def joint_step(workdir: Path):
    """One joint-phase training step of the quick demo (geometry phase trained first)."""
    import dataclasses

    from gsffs.configs import apply_overrides
    from gsffs.data import load_scene
    from gsffs.data.synthetic_room import ROOMS, generate_room
    from gsffs.train.config import TRAIN_PROFILES
    from gsffs.train.trainer import Trainer

    scene_dir = generate_room(workdir / "scene", dataclasses.replace(ROOMS["quick"], seed=0))
    cfg = apply_overrides(TRAIN_PROFILES["room-quick"], {"checkpoint_interval": 100_000})
    trainer = Trainer(load_scene(scene_dir), cfg, workdir / "run")
    print("[contention] training the quick room's geometry phase", flush=True)
    trainer.train(until=cfg.geometry.iterations, progress=False)
    for _ in range(3):  # the joint phase's set-up (features, prototypes) and warm-up
        trainer.step()
    return trainer.step


def measure(step, reps: int, threads: int) -> dict:
    """Alternating blocks: alone, busy at ``threads``, busy at the free cores' count
    (``adapt_threads``, what a run with no thread count given uses); medians and ratios."""
    alone, busy, adapted, counts = [], [], [], []
    for _ in range(2):
        alone.append(median_ms(step, reps))
        proc = subprocess.Popen([sys.executable, "-c", BUSY])
        try:
            time.sleep(0.5)  # let the scheduler see it
            busy.append(median_ms(step, reps))
            counts.append(adapt_threads())
            adapted.append(median_ms(step, reps))
            set_threads(threads)
        finally:
            proc.kill()
            proc.wait()
    a, b, c = median(alone), median(busy), median(adapted)
    return {
        "alone_ms": a, "busy_ms": b, "slowdown": b / a,
        "busy_adapted_ms": c, "slowdown_adapted": c / a, "adapted_threads": counts,
        "alone_runs": alone, "busy_runs": busy, "busy_adapted_runs": adapted,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--chunksize", type=int, nargs="+", default=[0])
    ap.add_argument("--render-reps", type=int, default=9)
    ap.add_argument("--joint-reps", type=int, default=7)
    ap.add_argument(
        "--figures", nargs="+", choices=("render", "joint"), default=["render", "joint"]
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import numba

    set_threads(args.threads)
    gflops = matmul_gflops()
    rows = []
    with tempfile.TemporaryDirectory(prefix="gsffs_contention_") as tmp:
        steps = {}
        if "render" in args.figures:
            steps["render quick point fwd+bwd"] = render_step()
        if "joint" in args.figures:
            steps["joint step"] = joint_step(Path(tmp))
        for chunk in args.chunksize:
            numba.set_parallel_chunksize(chunk)
            for name, step in steps.items():
                step()  # warm up at this chunk size
                reps = args.render_reps if name.startswith("render") else args.joint_reps
                r = measure(step, reps, args.threads)
                rows.append({"figure": name, "chunksize": chunk, **r})
                print(
                    f"[contention] {name}, chunksize {chunk}: alone {r['alone_ms']:.0f} ms, "
                    f"busy {r['busy_ms']:.0f} ms, slowdown {r['slowdown']:.2f}x; adapted to "
                    f"{r['adapted_threads']} threads {r['busy_adapted_ms']:.0f} ms, "
                    f"{r['slowdown_adapted']:.2f}x",
                    flush=True,
                )
        numba.set_parallel_chunksize(0)
    command = " ".join(["python", "benchmarks/contention.py", *sys.argv[1:]])
    import os

    report = {
        "command": command,
        "threads": args.threads,
        "threading_layer": numba.threading_layer(),
        "gomp_spincount": os.environ.get("GOMP_SPINCOUNT"),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "matmul_gflops": [gflops, matmul_gflops()],
        "rows": rows,
    }
    lines = [
        f"# Under load: alone vs one busy single-threaded process beside ({args.threads} "
        f"threads, numba layer {report['threading_layer']}, GOMP_SPINCOUNT "
        f"{report['gomp_spincount'] or 'unset (libgomp default)'})",
        "",
        f"Command: `{command}`; float32 matmul {report['matmul_gflops'][0]:.0f} / "
        f"{report['matmul_gflops'][1]:.0f} GFLOP/s (start / end). Medians; alone and busy "
        "blocks alternate twice. Losing one of two cores costs 2x at best. busy: the threads "
        "asked for; adapted: as many threads as free cores (gsffs.threads.adapt_threads, what "
        "a run with no thread count given does).",
        "",
        "| figure | numba chunksize | alone ms | busy ms | slowdown | adapted threads | "
        "busy adapted ms | slowdown adapted |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *[
            f"| {r['figure']} | {r['chunksize']} | {r['alone_ms']:.0f} | {r['busy_ms']:.0f} | "
            f"{r['slowdown']:.2f}x | {'/'.join(map(str, r['adapted_threads']))} | "
            f"{r['busy_adapted_ms']:.0f} | {r['slowdown_adapted']:.2f}x |"
            for r in rows
        ],
        "",
    ]
    table = "\n".join(lines)
    write_report(args.json, report, table)


if __name__ == "__main__":
    main()
