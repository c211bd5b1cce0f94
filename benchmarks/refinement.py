"""Refinement schedules compared: the paper's Adam against the cpu profile's L-BFGS (and, in
privacy mode, the label CE with and without its uniform mixture).

On a trained run and the first N query views of its scene, localizes each query from the
same retrieval start with every schedule below (the ``gsffs localize`` pipeline: Localizer,
LOCALIZE_PROFILES["cpu"] with overrides) and reports per schedule the median translation
(relative to the median camera-to-scene distance) and rotation errors, the objective
evaluations and the seconds per query. Writes JSON + a markdown table.

    python benchmarks/refinement.py --run RUN [--data PATH] [--downscale 8] [--mode feature]
        [--queries 6] [--threads 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from common import add_trained_run_arguments, open_trained_run, write_report

ROOT = Path(__file__).resolve().parents[1]

# name -> overrides of the cpu localization profile
SCHEDULES = {
    "Adam 60 + 80 steps (the cpu profile before L-BFGS)": dict(
        optimizer="adam", coarse_steps=60, fine_steps=80, coarse_lr=1.0, fine_lr=0.3
    ),
    "L-BFGS 20 + 30 iterations (the cpu profile)": {},
}
# privacy mode only: the label CE without the uniform mixture (LocalizeConfig.label_smoothing)
PRIVACY_SCHEDULES = {"L-BFGS 20 + 30, plain CE (label_smoothing 0)": dict(label_smoothing=0.0)}


def run(args: argparse.Namespace) -> dict:
    from gsffs.geometry import rotation_error_deg, translation_error
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import Localizer, initial_poses

    scene, model = open_trained_run(args)
    queries = scene.split("query")[: args.queries]
    rows = {}
    starts = None
    schedules = SCHEDULES | (PRIVACY_SCHEDULES if args.mode == "privacy" else {})
    for name, overrides in schedules.items():
        cfg = dataclasses.replace(LOCALIZE_PROFILES["cpu"], **overrides)
        loc = Localizer(model, scene, args.mode, cfg, n_threads=args.threads)
        starts = starts or initial_poses(loc, queries)  # one retrieval for all schedules
        per_query = []
        for i in queries:
            best, info = loc.localize(i, starts[i])
            per_query.append(
                {
                    "name": scene.names[i],
                    "t_rel": translation_error(best.w2c, scene.w2c[i]) / loc.distance,
                    "r_deg": rotation_error_deg(best.w2c, scene.w2c[i]),
                    "seconds": info["seconds"],
                    "evaluations": sum(lv["steps"] for lv in info["levels"]),
                    "status": info["status"],
                }
            )
            print(f"[refinement] {name}: {per_query[-1]}", flush=True)
        rows[name] = {
            "config": dataclasses.asdict(cfg),
            "median_t_rel": float(np.median([q["t_rel"] for q in per_query])),
            "median_r_deg": float(np.median([q["r_deg"] for q in per_query])),
            "seconds_per_query": float(np.mean([q["seconds"] for q in per_query])),
            "evaluations_per_query": float(np.mean([q["evaluations"] for q in per_query])),
            "per_query": per_query,
        }
    start_err = [
        (translation_error(starts[i][0], scene.w2c[i]) / loc.distance,
         rotation_error_deg(starts[i][0], scene.w2c[i]))
        for i in queries
    ]  # fmt: skip
    return {
        "data": str(args.data),
        "downscale": args.downscale,
        "run": str(args.run),
        "mode": args.mode,
        "threads": args.threads,
        "queries": [scene.names[i] for i in queries],
        "start_median_t_rel": float(np.median([e[0] for e in start_err])),
        "start_median_r_deg": float(np.median([e[1] for e in start_err])),
        "schedules": rows,
    }


def markdown(report: dict) -> str:
    lines = [
        f"Refinement schedules, {report['mode']} mode: {report['data']} "
        f"at 1/{report['downscale']:g}, "
        f"first {len(report['queries'])} query views, {report['threads']} thread(s), from encoder "
        f"retrieval (median start {100 * report['start_median_t_rel']:.2f}% / "
        f"{report['start_median_r_deg']:.2f} deg).",
        "",
        "| schedule | median t / scene dist | median R (deg) | evaluations / query | s / query |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in report["schedules"].items():
        lines.append(
            f"| {name} | {100 * r['median_t_rel']:.2f}% | {r['median_r_deg']:.3f} | "
            f"{r['evaluations_per_query']:.0f} | {r['seconds_per_query']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_trained_run_arguments(ap)
    ap.add_argument("--mode", default="feature", choices=["feature", "privacy", "photometric"])
    ap.add_argument("--queries", type=int, default=6, help="the first N query views")
    ap.add_argument("--json", default=None, help="default benchmarks/results/refinement_<mode>")
    args = ap.parse_args()
    t0 = time.perf_counter()
    report = run(args)
    report["total_seconds"] = time.perf_counter() - t0
    out = Path(args.json or ROOT / "benchmarks" / "results" / f"refinement_{args.mode}.json")
    write_report(out, report, markdown(report))


if __name__ == "__main__":
    main()
