"""The paper's distortion mask: how much of a render it drops, and what it does to localization.

For a GoF-trained run: (1) the rendered depth distortion at each query's true pose (GoF mode,
the fine level's camera), as quantiles over the covered pixels (alpha > min_alpha) and the
share of covered pixels above each threshold; (2) feature and privacy localization of the
query split (cpu profile, renders in GoF mode, the same retrieval starts for every threshold)
with ``max_distortion`` = each threshold (0 = no mask): medians, within 2 deg / 2 %, seconds
per query. Writes JSON + markdown (default benchmarks/results/distortion_mask_<scene>).

    python benchmarks/distortion_mask.py --run runs/fox --data ../shared/data/fox \
        --thresholds 0,T1,T2 [--modes feature,privacy] [--threads 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
from common import add_trained_run_arguments, open_trained_run, repo_relative, write_report

ROOT = Path(__file__).resolve().parents[1]
QUANTILES = (0.5, 0.75, 0.9, 0.95, 0.99)


def distortion_stats(localizer, scene, queries: list[int], thresholds: list[float]) -> dict:
    """Quantiles of the rendered distortion over covered pixels at the true query poses."""
    from gsffs.render import rasterize

    values = []
    ch = next(iter(localizer.channels.values()))  # any channels: distortion is geometry's
    for i in queries:
        w2c = torch.as_tensor(scene.w2c[i], dtype=torch.float32)
        with torch.no_grad():
            out = rasterize(*localizer.splats, ch, w2c, scene.cameras[i], mode="gof")
        covered = out.alpha > localizer.cfg.min_alpha
        values.append(out.extras["distortion"][covered])
    v = torch.cat(values).double()
    return {
        "covered_pixels": int(v.numel()),
        "quantiles": {f"{q:g}": float(torch.quantile(v, q)) for q in QUANTILES},
        "share_above": {f"{t:g}": float((v > t).double().mean()) for t in thresholds if t > 0},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    add_trained_run_arguments(ap)
    ap.add_argument("--thresholds", default="0", help="comma-separated max_distortion values")
    ap.add_argument("--modes", default="feature,privacy", help="feature, privacy or both")
    ap.add_argument("--json", default=None, help="report path (default benchmarks/results/...)")
    args = ap.parse_args()
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.evaluate import evaluate_poses
    from gsffs.localize.pipeline import Localizer, initial_poses, localize_queries

    scene, model = open_trained_run(args)
    if model.render_mode != "gof":
        raise SystemExit(f"{args.run} was trained with {model.render_mode}: no distortion map")
    thresholds = [float(t) for t in args.thresholds.split(",")]
    queries = scene.split("query")
    truth = {scene.names[i]: scene.w2c[i] for i in queries}
    distance = scene.scale_facts()["median_camera_distance"]
    metric = bool(scene.source.get("metric", False))
    base = LOCALIZE_PROFILES["cpu"]
    feature = Localizer(model, scene, "feature", base)
    stats = distortion_stats(feature, scene, queries, thresholds)
    starts = initial_poses(feature, queries)  # one set of starts for every row
    rows = []
    for mode in args.modes.split(","):
        for t in thresholds:
            cfg = dataclasses.replace(base, max_distortion=t)
            loc = Localizer(model, scene, mode, cfg)
            t0 = time.perf_counter()
            poses, recs = localize_queries(loc, queries, starts, progress=False)
            wall = time.perf_counter() - t0
            rep = evaluate_poses(poses, truth, metric, distance)
            rows.append(
                {
                    "mode": mode,
                    "max_distortion": t,
                    "median_r_deg": rep["median_r_err_deg"],
                    "median_t_rel": rep["median_t_rel"],
                    "within_2deg_2pct": float(
                        np.mean([q["r_err"] <= 2 and q["t_rel"] <= 0.02 for q in rep["per_query"]])
                    ),
                    "ok": sum(r["status"] == "ok" for r in recs),
                    "seconds_per_query": wall / len(queries),
                }
            )
            r = rows[-1]
            print(
                f"[distortion] {mode} max_distortion={t:g}: R {r['median_r_deg']:.3f} deg, "
                f"t {100 * r['median_t_rel']:.2f} %, {r['seconds_per_query']:.2f} s/query",
                flush=True,
            )
    report = {
        "run": repo_relative(args.run),
        "data": repo_relative(args.data),
        "queries": len(queries),
        "threads": args.threads,
        "distortion": stats,
        "rows": rows,
        "command": ["python", "benchmarks/distortion_mask.py", *sys.argv[1:]],
    }
    q = stats["quantiles"]
    above = ", ".join(f"{t}: {100 * s:.1f} %" for t, s in stats["share_above"].items())
    lines = [
        f"Distortion mask on {report['data']} ({len(queries)} queries, run {report['run']}, "
        f"{args.threads} threads, cpu profile, GoF renders, the same encoder-retrieval starts "
        "for every row).",
        "",
        "Rendered distortion at the true query poses over covered pixels: quantiles "
        + ", ".join(f"{k}: {v:.3g}" for k, v in q.items())
        + f"; share of covered pixels above each threshold: {above or '-'}.",
        "",
        "| mode | max_distortion | median R (deg) | median t | within 2 deg / 2 % | ok | s / q |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['mode']} | {r['max_distortion']:g} | {r['median_r_deg']:.3f} | "
            f"{100 * r['median_t_rel']:.2f} % | {100 * r['within_2deg_2pct']:.0f} % | "
            f"{r['ok']}/{len(queries)} | {r['seconds_per_query']:.2f} |"
        )
    lines += ["", f"Command: `python benchmarks/distortion_mask.py {' '.join(sys.argv[1:])}`", ""]
    scene_name = Path(args.data).resolve().name
    default = ROOT / "benchmarks" / "results" / f"distortion_mask_{scene_name}.json"
    write_report(args.json or default, report, "\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
