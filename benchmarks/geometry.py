"""Photometric scene reconstruction benchmark (issue: GoF-style geometry on CPU).

Trains the geometry phase on a scene (default ../shared/data/fox at 1/8 resolution, 135x240)
with the cpu profile twice in one run: the GoF configuration (ray-Gaussian mode, 3D filter,
depth-distortion and depth-normal losses) and a plain 3DGS row (EWA mode, no GoF losses), then
reports training wall time, final Gaussian count, peak memory (each run in its own process,
VmHWM), and PSNR / SSIM on the query views. Writes JSON and a markdown table.

    python benchmarks/geometry.py [--data PATH] [--downscale 8] [--json OUT] [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from common import peak_rss_mib

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "fox"


def contact_sheet(model, scene, indices: list[int], path: Path) -> None:
    """One row per view: real image | render | depth | normals (normals only in GoF mode)."""
    import numpy as np
    from PIL import Image

    from gsffs.train.nvs import depth_to_rgb, render_image

    rows = []
    for i in indices:
        out = render_image(model, scene, i)
        tiles = [scene.load_image(i), out.render.clamp(0, 1).numpy()]
        tiles.append(depth_to_rgb(out.depth.numpy(), out.alpha.numpy()))
        normals = out.extras.get("normals")
        if normals is not None:
            tiles.append((normals.numpy() + 1) / 2)
        rows.append(np.concatenate(tiles, 1))
    sheet = (np.clip(np.concatenate(rows, 0), 0, 1) * 255 + 0.5).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(path)


def run_one(
    data: str, downscale: float, mode: str, out: str, overrides: list[str], sheet: str
) -> dict:
    """Train one configuration in this process and evaluate it (called in a subprocess)."""
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.data import load_scene
    from gsffs.model.scene_file import SceneModel
    from gsffs.train.config import TRAIN_PROFILES
    from gsffs.train.nvs import evaluate_nvs
    from gsffs.train.trainer import Trainer

    cfg = TRAIN_PROFILES["cpu"]
    sets = {"image_downscale": downscale, "geometry.render_mode": mode}
    if mode == "ewa":  # plain 3DGS: no GoF regularisers
        sets.update({"geometry.lambda_distortion": 0.0, "geometry.lambda_normal": 0.0})
    cfg = apply_overrides(cfg, {**sets, **parse_set_args(overrides)})
    scene = load_scene(data, downscale=downscale)
    t0 = time.perf_counter()
    result = Trainer(scene, cfg, out).train(until=cfg.geometry.iterations, progress=True)
    train_s = time.perf_counter() - t0
    model = SceneModel.load(out)
    views = scene.split("query") or scene.split("mapping")
    nvs = evaluate_nvs(model, scene, views)
    contact_sheet(model, scene, views[:: max(1, len(views) // 4)][:4], Path(sheet))
    return {
        "mode": mode,
        "iterations": result["iterations"],
        "train_seconds": train_s,
        "gaussians": result["gaussians"],
        "peak_rss_mib": peak_rss_mib(),
        "query_psnr": nvs["mean_psnr"],
        "query_ssim": nvs["mean_ssim"],
        "num_query": nvs["num_images"],
        "resolution": f"{scene.cameras[0].width}x{scene.cameras[0].height}",
        "per_image_psnr": {r["name"]: r["psnr"] for r in nvs["images"]},
        "sheet": sheet,
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument("--downscale", type=float, default=8.0)
    ap.add_argument("--out", default="/tmp/gsffs_bench_geometry", help="run folders go here")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "geometry.json"))
    ap.add_argument("--modes", default="gof,ewa")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument(
        "--quick", action="store_true", help="a few hundred iterations, for a smoke test"
    )
    ap.add_argument("--_child", nargs=2, metavar=("MODE", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.quick:
        args.overrides = ["geometry.iterations=300", "total_iterations=300", *args.overrides]
    if args._child:
        mode, out = args._child
        sheet = str(Path(args.json).with_suffix("")) + f"_{mode}_queries.png"
        result = run_one(args.data, args.downscale, mode, out, args.overrides, sheet)
        print("RESULT " + json.dumps(result))
        return 0
    rows = []
    for mode in args.modes.split(","):
        cmd = [
            sys.executable,
            __file__,
            "--data",
            args.data,
            "--downscale",
            str(args.downscale),
            "--json",
            args.json,
            "--_child",
            mode,
            str(Path(args.out) / mode),
        ]
        for o in args.overrides:
            cmd += ["--set", o]
        print(f"[geometry] training mode={mode} ...", flush=True)
        proc = subprocess.run(cmd, capture_output=False, text=True, stdout=subprocess.PIPE)
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
        if proc.returncode != 0 or line is None:
            print(proc.stdout)
            raise SystemExit(f"mode {mode} failed (exit {proc.returncode})")
        rows.append(json.loads(line[len("RESULT ") :]))
        print(f"[geometry] {rows[-1]}", flush=True)
    report = {
        "data": args.data,
        "downscale": args.downscale,
        "profile": "cpu",
        "overrides": args.overrides,
        "rows": rows,
    }
    from gsffs.atomic import write_json_atomic, write_text_atomic

    out_json = Path(args.json)
    write_json_atomic(out_json, report)
    md = [
        "| mode | iterations | train (s) | Gaussians | peak RSS (MiB) | query PSNR | query SSIM |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        name = (
            "GoF (ray-Gaussian, 3D filter, GoF losses)"
            if r["mode"] == "gof"
            else "3DGS (EWA, no GoF losses)"
        )
        md.append(
            f"| {name} | {r['iterations']} | {r['train_seconds']:.0f} | {r['gaussians']} | "
            f"{r['peak_rss_mib']:.0f} | {r['query_psnr']:.2f} | {r['query_ssim']:.3f} |"
        )
    table = "\n".join(md)
    sheets = ", ".join(f"`{Path(r['sheet']).name}` ({r['mode']})" for r in rows)
    write_text_atomic(
        out_json.with_suffix(".md"),
        f"Geometry benchmark: {args.data} at 1/{args.downscale:g} ({rows[0]['resolution']}), "
        f"cpu profile, geometry phase only, {rows[0]['num_query']} query views (held out of "
        f"training), each mode trained in its own process.\n\n{table}\n\n"
        f"Query views, real | render | depth | normals: {sheets}.\n",
    )
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
