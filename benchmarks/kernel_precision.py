"""Gradient precision of the float32 EWA kernels against the float64 torch reference.

On a few random scenes of the kernel tests (tests/test_render_kernels.make_scene: 400
Gaussians with the corner cases, random upstream gradients on colour and alpha), the float32
kernels' gradients of every input are compared with the reference evaluated in float64 on
the same (float64) scene: max |g32 - g64| / max |g64| per input, the worst over the scenes.
float32 itself rounds at ~6e-8 relative, so what exceeds that is the kernels' arithmetic.

    python benchmarks/kernel_precision.py [--json benchmarks/results/kernel_precision.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from common import write_report

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / "tests"))

from test_render_kernels import _bins, make_scene  # noqa: E402

from gsffs.render.ewa import rasterize_to_pixels  # noqa: E402
from gsffs.render.reference import rasterize_to_pixels_reference  # noqa: E402

SCENES = ((64, 48, 3), (48, 40, 50), (96, 64, 16))  # width, height, channels
INPUTS = ("means2d", "conics", "opacities", "colors")


def gradients(fn, scene, dtype, v_render, v_alpha) -> list[torch.Tensor]:
    leaves = [scene[k].to(dtype).clone().requires_grad_(True) for k in INPUTS]
    render, alpha, _ = fn(*leaves, _bins(scene))
    ((render * v_render.to(dtype)).sum() + (alpha * v_alpha.to(dtype)).sum()).backward()
    return [x.grad.double() for x in leaves]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    worst = dict.fromkeys(INPUTS, 0.0)
    for seed, (width, height, n_ch) in enumerate(SCENES):
        scene = make_scene(400, width, height, n_ch, seed=10 + seed, dtype=torch.float64)
        gen = torch.Generator().manual_seed(seed)
        v_render = torch.randn(height, width, n_ch, generator=gen, dtype=torch.float64)
        v_alpha = torch.randn(height, width, generator=gen, dtype=torch.float64)
        ref = gradients(rasterize_to_pixels_reference, scene, torch.float64, v_render, v_alpha)
        out = gradients(rasterize_to_pixels, scene, torch.float32, v_render, v_alpha)
        for name, g_ref, g_out in zip(INPUTS, ref, out, strict=True):
            err = float((g_out - g_ref).abs().max() / g_ref.abs().max())
            worst[name] = max(worst[name], err)
    command = " ".join(["python", "benchmarks/kernel_precision.py", *sys.argv[1:]])
    table = "\n".join(
        [
            "# float32 EWA kernel gradients against the float64 reference",
            "",
            f"Command: `{command}`; scenes (width, height, C): {list(SCENES)}; max |g32 - g64| / "
            "max |g64| per input, worst scene.",
            "",
            "| input | relative error |",
            "| --- | --- |",
            *[f"| {k} | {v:.1e} |" for k, v in worst.items()],
            "",
        ]
    )
    report = {"command": command, "scenes": SCENES, "max_relative_error": worst}
    write_report(args.json, report, table)


if __name__ == "__main__":
    main()
