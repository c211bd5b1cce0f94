"""Render benchmark: the numba CPU rasterizer against the torch reference.

For a grid of (Gaussians) x (image size) x (channels C): forward ms, forward+backward ms
(gradients to the pose twist and every Gaussian parameter), (pixel, Gaussian) pairs the
forward kernel evaluated, pairs per second, peak memory, the same for the torch reference
where it fits, the error against the reference, and the machine's float32 matmul GFLOP/s
measured in the same run (so that figures survive a noisy shared machine; docs/method.md §5).

Every point runs in a fresh subprocess (one per backend) whose peak RSS (VmHWM in
/proc/self/status) is its peak memory; ``rss_base_mb`` is its RSS just before the timed work.
Note: ``rasterize`` appends the camera depth as one extra channel, so a point with C channels
blends C + 1.

    python benchmarks/render.py --quick [--mode gof]     # one point, < 1 min
    python benchmarks/render.py --json benchmarks/results/render.json   # the full grid
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from common import median_ms

from gsffs.threads import set_threads

GRID_N = (10_000, 30_000, 100_000)
GRID_SIZE = ((160, 120), (320, 240), (640, 480))
GRID_C = (3, 16, 50)
QUICK = (30_000, 320, 240, 50)
TARGET_ISECT_PER_TILE = 650  # at the quick point (docs/method.md §5)
# The reference keeps ~15 [pixels x list] float tensors per tile for autograd: skip it
# above this many dense (pixel, list entry) pairs (~60 bytes each, so ~6 GB).
REF_MAX_DENSE_PAIRS = 1.0e8
RESULTS = Path(__file__).resolve().parent / "results"


def _vm_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return -1


def matmul_gflops(n: int = 1024, min_time: float = 0.5) -> float:
    """torch float32 matmul rate (2 n^3 flops per product), best of repeated runs."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best, spent = math.inf, 0.0
    while spent < min_time:
        t0 = time.perf_counter()
        a @ b
        dt = time.perf_counter() - t0
        best, spent = min(best, dt), spent + dt
    return 2 * n**3 / best / 1e9


def make_scene(n: int, n_ch: int, width: int, height: int, gauss_scale: float, seed: int = 0):
    """Random Gaussians in a box in front of an off-center pinhole camera at the origin."""
    import torch

    g = torch.Generator().manual_seed(seed)
    z0, z1 = 3.0, 9.0
    lo = torch.tensor([-0.45 * z1, -0.35 * z1, z0])
    hi = torch.tensor([0.45 * z1, 0.35 * z1, z1])
    means = lo + (hi - lo) * torch.rand(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    scales = gauss_scale * (0.5 + torch.rand(n, 3, generator=g))
    opac = 0.05 + 0.9 * torch.rand(n, generator=g)
    channels = torch.rand(n, n_ch, generator=g)
    f = 0.9 * width  # the same field of view at every resolution
    camera = (f, f, 0.52 * width, 0.47 * height, width, height)
    return (means, quats, scales, opac, channels), camera


def intersections_per_tile(n, width, height, gauss_scale) -> float:
    import torch

    from gsffs.render import bin_gaussians, project_gaussians

    scene, cam = make_scene(n, 1, width, height, gauss_scale)
    with torch.no_grad():
        proj = project_gaussians(*scene[:4], torch.eye(4), *cam)
        flat = bin_gaussians(proj.means2d, proj.radii, proj.depths, width, height).flatten_ids
    return flat.numel() / (math.ceil(width / 16) * math.ceil(height / 16))


def calibrate_scale() -> float:
    """Gaussian scale giving ~650 intersections per tile at the quick point (secant in log)."""
    n, w, h, _ = QUICK
    s0, s1 = 0.05, 0.1
    f0 = math.log(intersections_per_tile(n, w, h, s0) / TARGET_ISECT_PER_TILE)
    for _ in range(8):
        f1 = math.log(intersections_per_tile(n, w, h, s1) / TARGET_ISECT_PER_TILE)
        if abs(f1) < 0.01 or f1 == f0:
            break
        s0, s1, f0 = s1, math.exp(math.log(s1) - f1 * (math.log(s1) - math.log(s0)) / (f1 - f0)), f1
    return s1


def run_point(n, width, height, n_ch, backend, threads, gauss_scale, mode="ewa") -> dict:
    """One grid point with one backend, in this (fresh) process."""
    import numba
    import torch

    from gsffs.geometry import left_update
    from gsffs.render import bin_gaussians, project_gaussians, rasterize

    if threads:
        set_threads(threads)
    gflops = matmul_gflops()
    scene, cam = make_scene(n, n_ch, width, height, gauss_scale)
    viewmat = torch.eye(4)
    w = torch.randn(height, width, n_ch, generator=torch.Generator().manual_seed(1))
    n_tiles = math.ceil(width / 16) * math.ceil(height / 16)

    def forward():
        with torch.no_grad():
            return rasterize(
                *scene, viewmat, cam, backend=backend, n_threads=threads or None, mode=mode
            )

    def forward_backward():
        leaves = [x.clone().requires_grad_(True) for x in scene]
        xi = torch.zeros(6, requires_grad=True)
        pose = left_update(xi, viewmat)
        out = rasterize(*leaves, pose, cam, backend=backend, n_threads=threads or None, mode=mode)
        loss = (out.render * w).sum() + out.alpha.sum() + 0.1 * out.depth.sum()
        loss.backward()
        return out, xi.grad

    with torch.no_grad():  # the intersection count decides whether the reference fits
        proj = project_gaussians(*scene[:4], viewmat, *cam)
        n_isect = bin_gaussians(
            proj.means2d, proj.radii, proj.depths, width, height
        ).n_intersections
    dense = 256 * n_isect
    rec = {
        "n_gaussians": n, "width": width, "height": height, "channels": n_ch,
        "backend": backend, "mode": mode, "threads": threads or numba.get_num_threads(),
        "n_intersections": n_isect, "intersections_per_tile": n_isect / n_tiles,
        "n_visible": int((proj.radii > 0).sum()), "matmul_gflops": gflops,
    }  # fmt: skip
    if backend == "reference" and dense > REF_MAX_DENSE_PAIRS:
        rec["skipped"] = (
            f"reference skipped: {dense:.2e} dense (pixel, list) pairs > {REF_MAX_DENSE_PAIRS:.0e}"
            " (memory / time)"
        )
        return rec
    rss_base = _vm_kb("VmRSS")
    if backend == "numba":
        out = forward()  # warm-up (numba compile / load from cache)
        forward_backward()
        rec["fwd_ms"] = median_ms(forward, 3, 2.0)
        rec["fwd_bwd_ms"] = median_ms(forward_backward, 3, 2.0)
    else:  # one run each: the reference is slow
        t0 = time.perf_counter()
        out = forward()
        rec["fwd_ms"] = 1e3 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        res, pose_grad = forward_backward()
        rec["fwd_bwd_ms"] = 1e3 * (time.perf_counter() - t0)
    rec["peak_rss_mb"] = _vm_kb("VmHWM") / 1024
    rec["rss_base_mb"] = rss_base / 1024
    # The calibration counts 16-px tiles; the renderer's own (8-px) tiles give this count.
    rec["n_intersections_render"] = out.n_intersections
    if backend == "numba":
        rec["n_pairs"] = out.n_pairs
        rec["pairs_per_s_fwd"] = out.n_pairs / (rec["fwd_ms"] / 1e3)
        rec["pairs_per_s_fwd_bwd"] = out.n_pairs / (rec["fwd_bwd_ms"] / 1e3)
    else:
        # Compare against the numba kernel here (after the reference's peak was read).
        leaves = [x.clone().requires_grad_(True) for x in scene]
        xi = torch.zeros(6, requires_grad=True)
        fast = rasterize(*leaves, left_update(xi, viewmat), cam, backend="numba", mode=mode)
        loss = (fast.render * w).sum() + fast.alpha.sum() + 0.1 * fast.depth.sum()
        loss.backward()
        fast_grad = xi.grad
        err = max(
            float((fast.render - res.render).abs().max()),
            float((fast.alpha - res.alpha).abs().max()),
        )
        rec["max_abs_err_vs_reference"] = err
        # A float32 exp rounding on either side of the 1/255 cut flips one pair: count them.
        rec["frac_pixels_err_gt_1e-4"] = float(
            ((fast.render - res.render).abs().amax(-1) > 1e-4).float().mean()
        )
        rec["max_abs_err_depth_vs_reference"] = float((fast.depth - res.depth).abs().max())
        rec["pose_grad_rel_err"] = float((fast_grad - pose_grad).norm() / pose_grad.norm())
    return rec


def _spawn(n, width, height, n_ch, backend, threads, gauss_scale, mode) -> dict:
    cmd = [
        sys.executable, __file__, "--point", str(n), str(width), str(height), str(n_ch),
        "--backend", backend, "--threads", str(threads), "--scale", repr(gauss_scale),
        "--mode", mode,
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"backend": backend, "error": proc.stderr[-2000:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _combine(fast: dict, ref: dict) -> dict:
    point = {k: fast.get(k) for k in ("n_gaussians", "width", "height", "channels", "mode",
                                      "n_intersections", "intersections_per_tile",
                                      "n_intersections_render", "n_visible",
                                      "threads")}  # fmt: skip
    for key in ("fwd_ms", "fwd_bwd_ms", "n_pairs", "pairs_per_s_fwd", "pairs_per_s_fwd_bwd",
                "peak_rss_mb", "rss_base_mb"):  # fmt: skip
        point[key] = fast.get(key)
    point["matmul_gflops"] = fast.get("matmul_gflops")
    if fast.get("pairs_per_s_fwd_bwd") and fast.get("matmul_gflops"):
        # Pairs per matmul flop: a machine-speed-normalised throughput.
        point["pairs_per_matmul_gflop_fwd_bwd"] = (
            fast["pairs_per_s_fwd_bwd"] / fast["matmul_gflops"]
        )
    point["reference"] = {k: ref.get(k) for k in ("fwd_ms", "fwd_bwd_ms", "peak_rss_mb",
                                                   "rss_base_mb", "matmul_gflops", "skipped",
                                                   "error") if k in ref}  # fmt: skip
    if "fwd_bwd_ms" in ref and fast.get("fwd_bwd_ms"):
        point["speedup_fwd_vs_reference"] = ref["fwd_ms"] / fast["fwd_ms"]
        point["speedup_fwd_bwd_vs_reference"] = ref["fwd_bwd_ms"] / fast["fwd_bwd_ms"]
        point["max_abs_err_vs_reference"] = ref["max_abs_err_vs_reference"]
        point["max_abs_err_depth_vs_reference"] = ref["max_abs_err_depth_vs_reference"]
        point["frac_pixels_err_gt_1e-4"] = ref["frac_pixels_err_gt_1e-4"]
        point["pose_grad_rel_err"] = ref["pose_grad_rel_err"]
    if "error" in fast:
        point["error"] = fast["error"]
    return point


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def markdown(result: dict) -> str:
    lines = [
        f"# Render benchmark ({'quick' if result['quick'] else 'grid'}, {result['mode']} mode)",
        "",
        f"{result['machine']['cpu']}, {result['threads']} thread(s), torch "
        f"{result['machine']['torch']}, numba {result['machine']['numba']}; float32 matmul "
        f"{result['matmul_gflops']:.1f} GFLOP/s (start) / {result['matmul_gflops_end']:.1f} (end). "
        "C channels + 1 depth channel blended; pairs = (pixel, Gaussian) pairs evaluated by "
        "the forward kernel; peak = process VmHWM. Command: `" + result["command"] + "`",
        "",
        "| N | image | C | isect/16px tile | Mpairs | fwd ms | fwd+bwd ms | Mpairs/s fwd+bwd | "
        "peak MB | ref fwd+bwd ms | speedup fwd+bwd | max err | pose grad rel err | "
        "matmul GFLOP/s |",
        "|" + "---|" * 14,
    ]
    for p in result["points"]:
        ref = p.get("reference", {})
        ref_ms = _fmt(ref.get("fwd_bwd_ms"), ".0f") if "skipped" not in ref else "skipped"
        lines.append(
            f"| {p['n_gaussians']} | {p['width']}x{p['height']} | {p['channels']} | "
            f"{_fmt(p.get('intersections_per_tile'), '.0f')} | "
            f"{_fmt(p['n_pairs'] and p['n_pairs'] / 1e6, '.1f')} | {_fmt(p['fwd_ms'], '.1f')} | "
            f"{_fmt(p['fwd_bwd_ms'], '.1f')} | "
            f"{_fmt(p['pairs_per_s_fwd_bwd'] and p['pairs_per_s_fwd_bwd'] / 1e6, '.0f')} | "
            f"{_fmt(p['peak_rss_mb'], '.0f')} | {ref_ms} | "
            f"{_fmt(p.get('speedup_fwd_bwd_vs_reference'), '.1f')} | "
            f"{_fmt(p.get('max_abs_err_vs_reference'), '.1e')} | "
            f"{_fmt(p.get('pose_grad_rel_err'), '.1e')} | {_fmt(p['matmul_gflops'], '.1f')} |"
        )
    skipped = [p for p in result["points"] if "skipped" in p.get("reference", {})]
    if skipped:
        lines += [
            "",
            f"Reference skipped at {len(skipped)} point(s): {skipped[0]['reference']['skipped']}.",
        ]
    return "\n".join(lines) + "\n"


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" x{os.cpu_count()}"
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one point: 30k Gaussians, 320x240, C=50")
    ap.add_argument("--json", type=Path, help="write every figure here")
    ap.add_argument("--md", type=Path, help="markdown table (default: next to --json)")
    ap.add_argument("--threads", type=int, default=0, help="torch and numba threads (0: default)")
    ap.add_argument("--no-reference", action="store_true", help="skip the torch reference")
    ap.add_argument("--mode", choices=("ewa", "gof"), default="ewa", help="pixel stage")
    ap.add_argument("--point", nargs=4, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--backend", default="numba", help=argparse.SUPPRESS)
    ap.add_argument("--scale", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

    if args.point:  # child process: one point, one backend, JSON on stdout
        point = run_point(*args.point, args.backend, args.threads, args.scale, args.mode)
        print(json.dumps(point))
        return 0

    import numba
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    gflops = matmul_gflops()
    print(f"float32 matmul: {gflops:.1f} GFLOP/s", flush=True)
    scale = calibrate_scale()
    print(f"Gaussian scale {scale:.4f} -> ~{TARGET_ISECT_PER_TILE} intersections/tile at "
          f"{QUICK[0]} Gaussians {QUICK[1]}x{QUICK[2]}", flush=True)  # fmt: skip
    grid = [QUICK] if args.quick else [
        (n, w, h, c) for n in GRID_N for (w, h) in GRID_SIZE for c in GRID_C
    ]  # fmt: skip
    points = []
    for i, (n, w, h, c) in enumerate(grid):
        t0 = time.perf_counter()
        fast = _spawn(n, w, h, c, "numba", args.threads, scale, args.mode)
        ref = {"skipped": "--no-reference"} if args.no_reference else _spawn(
            n, w, h, c, "reference", args.threads, scale, args.mode
        )  # fmt: skip
        point = _combine(fast, ref)
        points.append(point)
        rate = point["pairs_per_s_fwd_bwd"]
        msg = (f"[{i + 1}/{len(grid)}] N={n} {w}x{h} C={c}: "
               f"fwd {_fmt(point['fwd_ms'], '.1f')} ms, "
               f"fwd+bwd {_fmt(point['fwd_bwd_ms'], '.1f')} ms, "
               f"{_fmt(rate and rate / 1e6, '.0f')} Mpairs/s fwd+bwd")  # fmt: skip
        if "speedup_fwd_bwd_vs_reference" in point:
            msg += (f", reference {point['reference']['fwd_bwd_ms']:.0f} ms "
                    f"(x{point['speedup_fwd_bwd_vs_reference']:.1f}), "
                    f"max err {point['max_abs_err_vs_reference']:.1e}, "
                    f"pose grad rel err {point['pose_grad_rel_err']:.1e}")  # fmt: skip
        elif "skipped" in point["reference"]:
            msg += f"; {point['reference']['skipped']}"
        for side in (fast, ref):
            if "error" in side:
                msg += f"\n  {side['backend']} FAILED: {side['error']}"
        print(msg + f"  [{time.perf_counter() - t0:.0f} s]", flush=True)
    result = {
        "quick": bool(args.quick),
        "command": " ".join(["python", "benchmarks/render.py", *(argv or sys.argv[1:])]),
        "machine": {
            "cpu": _cpu_name(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numba": numba.__version__,
        },  # fmt: skip
        "threads": args.threads or torch.get_num_threads(),
        "mode": args.mode,
        "matmul_gflops": gflops,
        "matmul_gflops_end": matmul_gflops(),
        "gaussian_scale": scale,
        "points": points,
        "wall_s": time.perf_counter() - t_start,
    }
    if args.quick and points:
        # The headline figures of the one point, also at the top level.
        for key in ("fwd_ms", "fwd_bwd_ms", "n_pairs", "pairs_per_s_fwd_bwd",
                    "speedup_fwd_bwd_vs_reference", "max_abs_err_vs_reference",
                    "pose_grad_rel_err", "peak_rss_mb"):  # fmt: skip
            result[key] = points[0].get(key)
    md = markdown(result)
    print(md)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        md_path = args.md or args.json.with_suffix(".md")
        md_path.write_text(md)
        print(f"wrote {args.json} and {md_path}")
    elif args.md:
        args.md.write_text(md)
    print(f"total {result['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
