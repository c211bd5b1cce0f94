"""Backward cost of a loss on sampled pixels against one on the whole image (EWA, numba).

The EWA backward kernel skips the pixels whose upstream gradient is zero, and both backward
kernels fill and reduce only the per-entry gradient rows that reach a pixel, so a loss that
reads a few sampled pixels (the joint phase's cross-view render: ~1k pixel pairs per level)
pays for those pixels, not for the image. This measures forward + backward with a dense
upstream gradient and with one on ``--pixels`` random pixels, alternating in one process (the
machine is shared and noisy), on random Gaussians at the fox working size with the channels
of the joint phase's full-resolution render (RGB + 16 features + K scores).

    python benchmarks/sparse_backward.py     # ~1 min; writes results/sparse_backward.{json,md}
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from common import write_report
from render import calibrate_scale, make_scene

from gsffs.threads import set_threads

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gaussians", type=int, default=70_000)
    ap.add_argument("--size", default="240x135", help="WIDTHxHEIGHT")
    ap.add_argument("--channels", type=int, default=3 + 16 + 34)
    ap.add_argument("--pixels", type=int, default=1024, help="pixels with a gradient (sparse)")
    ap.add_argument("--reps", type=int, default=10, help="per case, alternating")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=str(RESULTS / "sparse_backward.json"))
    args = ap.parse_args(argv)

    import torch

    from gsffs.render import rasterize

    set_threads(args.threads)
    width, height = (int(v) for v in args.size.split("x"))
    scene, camera = make_scene(args.gaussians, args.channels, width, height, calibrate_scale())
    gen = torch.Generator().manual_seed(0)
    dense = torch.randn(height, width, args.channels, generator=gen)
    mask = torch.zeros(height * width, dtype=torch.bool)
    mask[torch.randperm(height * width, generator=gen)[: args.pixels]] = True
    sparse = dense * mask.reshape(height, width, 1)
    leaves = [t.clone().requires_grad_(True) for t in scene]

    def step(v_render: torch.Tensor | None) -> float:
        for x in leaves:
            x.grad = None
        t0 = time.perf_counter()
        out = rasterize(*leaves, torch.eye(4), camera, n_threads=args.threads)
        if v_render is not None:
            (out.render * v_render).sum().backward()
        return 1e3 * (time.perf_counter() - t0)

    cases = {"forward only": None, "dense gradient": dense, "sparse gradient": sparse}
    for v in cases.values():  # compile and warm up
        step(v)
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(args.reps):
        for name, v in cases.items():
            times[name].append(step(v))
    med = {k: statistics.median(v) for k, v in times.items()}
    fwd = med["forward only"]
    result = {
        "gaussians": args.gaussians,
        "size": f"{width}x{height}",
        "channels": args.channels,
        "sparse_pixels": args.pixels,
        "threads": args.threads,
        "median_ms": med,
        "backward_ms": {k: med[k] - fwd for k in ("dense gradient", "sparse gradient")},
        "all_ms": times,
    }
    lines = [
        f"EWA forward + backward, numba, {args.gaussians} random Gaussians, {width}x{height}, "
        f"{args.channels} channels, {args.threads} threads; median of {args.reps} alternating "
        f"runs; sparse = upstream gradient on {args.pixels} random pixels.",
        "",
        "| upstream gradient | forward + backward (ms) | backward (ms) |",
        "| --- | --- | --- |",
        f"| none (forward only) | {fwd:.0f} | - |",
    ]
    for k in ("dense gradient", "sparse gradient"):
        lines.append(f"| {k.split()[0]} | {med[k]:.0f} | {med[k] - fwd:.0f} |")
    write_report(args.json, result, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
