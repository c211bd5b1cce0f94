"""GoF ray-Gaussian kernels against the EWA kernels: ms and pairs/s, forward and fwd+bwd.

The scene is ``benchmarks/render.py``'s (random Gaussians in front of an off-center camera,
scale calibrated to ~650 intersections per tile at 30k Gaussians, 320x240). Both modes
rasterize the same tile lists (EWA projection + binning, as GoF bins). Timed: the
rasterize-to-pixels stage only (projection, binning and the GoF precompute are shared,
cheap torch work), EWA with C + 1 channels (``rasterize`` blends the depth as one more),
GoF with C channels plus its normal, depth, median depth and distortion. The machine's
float32 matmul rate is printed alongside (noisy shared machine, docs/method.md §5).

    python benchmarks/render_gof.py [--n 30000] [--size 320 240] [--channels 16] \
        [--json benchmarks/results/render_gof.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import median_ms, write_report  # noqa: E402
from render import calibrate_scale, make_scene, matmul_gflops  # noqa: E402

from gsffs.render import bin_gaussians, project_gaussians  # noqa: E402
from gsffs.render.ewa import rasterize_to_pixels  # noqa: E402
from gsffs.render.gof import gof_ray_params, rasterize_gof  # noqa: E402
from gsffs.render.reference import GOF_NEAR  # noqa: E402
from gsffs.threads import set_threads


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30_000)
    ap.add_argument("--size", type=int, nargs=2, default=(320, 240))
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here (+ .md)")
    args = ap.parse_args()
    if args.threads:
        set_threads(args.threads)
    width, height = args.size
    scale = calibrate_scale()
    (means, quats, scales, opac, channels), cam = make_scene(
        args.n, args.channels, width, height, scale
    )
    fx, fy, cx, cy = cam[:4]
    gflops_start = matmul_gflops()
    viewmat = torch.eye(4)
    with torch.no_grad():
        proj = project_gaussians(
            means, quats, scales, opac, viewmat, fx, fy, cx, cy, width, height, near=GOF_NEAR
        )
        bins = bin_gaussians(proj.means2d, proj.radii, proj.depths, width, height)
        params = gof_ray_params(means, quats, scales, viewmat)
    ewa_colors = torch.cat([channels, proj.depths[:, None]], 1)
    n_isect = bins.n_intersections
    print(
        f"N={args.n} {width}x{height} C={args.channels}: {n_isect} intersections "
        f"({n_isect / bins.n_tiles:.0f} per tile), matmul {gflops_start:.0f} GFLOP/s"
    )
    g = torch.Generator().manual_seed(1)
    w_render = torch.randn(height, width, args.channels, generator=g)
    w_ewa = torch.randn(height, width, args.channels + 1, generator=g)
    w_map = torch.randn(height, width, generator=g)
    w_normal = torch.randn(height, width, 3, generator=g)

    def ewa(backward: bool, stats: dict):
        leaves = [x.clone().requires_grad_(backward) for x in (proj.means2d, proj.conics, opac)]
        col = ewa_colors.clone().requires_grad_(backward)
        render, alpha, _ = rasterize_to_pixels(*leaves, col, bins, stats=stats)
        if backward:
            ((render * w_ewa).sum() + (alpha * w_map).sum()).backward()

    def gof(backward: bool, stats: dict):
        leaves = [x.clone().requires_grad_(backward) for x in (params, opac, channels)]
        out = rasterize_gof(*leaves, bins, fx, fy, cx, cy, stats=stats)
        if backward:
            loss = (out.render * w_render).sum() + (out.normal * w_normal).sum()
            loss = (
                loss + ((out.alpha + out.depth + out.median_depth + out.distortion) * w_map).sum()
            )
            loss.backward()

    # Interleaved repetitions, best of each: other jobs share this machine (noisy timings).
    fns = {"ewa": ewa, "gof": gof}
    pairs = {}
    for name, fn in fns.items():
        stats: dict = {}
        fn(True, stats)  # compile / warm up
        pairs[name] = stats["pairs"]
    best = {(name, bwd): float("inf") for name in fns for bwd in (False, True)}
    for _ in range(args.reps):
        for name, fn in fns.items():
            for bwd in (False, True):
                best[name, bwd] = min(best[name, bwd], median_ms(lambda f=fn, b=bwd: f(b, {}), 1))
    results = {}
    for name in fns:
        fwd, fwd_bwd, n_pairs = best[name, False], best[name, True], pairs[name]
        results[name] = (fwd, fwd_bwd, n_pairs)
        print(
            f"{name}: forward {fwd:7.1f} ms  fwd+bwd {fwd_bwd:7.1f} ms  pairs {n_pairs / 1e6:.2f} M"
            f"  -> {n_pairs / fwd * 1e-3:6.1f} M pairs/s fwd, "
            f"{n_pairs / fwd_bwd * 1e-3:6.1f} fwd+bwd"
        )
    (ef, eb, ep), (gf, gb, gp) = results["ewa"], results["gof"]
    print(
        f"gof / ewa pairs/s: forward {(gp / gf) / (ep / ef):.2f}, "
        f"fwd+bwd {(gp / gb) / (ep / eb):.2f}"
    )
    if args.json is not None:
        gflops_end = matmul_gflops()
        threads = torch.get_num_threads()
        command = " ".join(["python", "benchmarks/render_gof.py", *sys.argv[1:]])
        rows = [
            {
                "mode": name,
                "forward_ms": fwd,
                "fwd_bwd_ms": fwd_bwd,
                "mpairs": n_pairs / 1e6,
                "mpairs_per_s_forward": n_pairs / fwd * 1e-3,
                "mpairs_per_s_fwd_bwd": n_pairs / fwd_bwd * 1e-3,
            }
            for name, (fwd, fwd_bwd, n_pairs) in results.items()
        ]
        report = {
            "command": command,
            "gaussians": args.n,
            "size": [width, height],
            "channels": args.channels,
            "intersections_per_tile": n_isect / bins.n_tiles,
            "threads": threads,
            "matmul_gflops": [gflops_start, gflops_end],
            "rows": rows,
        }
        table = "\n".join(
            [
                f"# GoF vs EWA rasterize-to-pixels ({args.n} Gaussians, {width}x{height}, "
                f"C={args.channels}, {threads} thread(s))",
                "",
                f"Command: `{command}`; float32 matmul {gflops_start:.0f} / {gflops_end:.0f} "
                "GFLOP/s (start / end); best of the interleaved repetitions.",
                "",
                "| mode | forward ms | fwd+bwd ms | M pairs | M pairs/s fwd | M pairs/s fwd+bwd |",
                "| --- | --- | --- | --- | --- | --- |",
                *[
                    f"| {r['mode']} | {r['forward_ms']:.1f} | {r['fwd_bwd_ms']:.1f} | "
                    f"{r['mpairs']:.2f} | {r['mpairs_per_s_forward']:.1f} | "
                    f"{r['mpairs_per_s_fwd_bwd']:.1f} |"
                    for r in rows
                ],
                "",
            ]
        )
        write_report(args.json, report, table)


if __name__ == "__main__":
    main()
