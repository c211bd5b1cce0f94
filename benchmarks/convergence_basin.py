"""How far off may the initial pose be? Refinement from the true pose of every query, moved by
a fixed rotation (about a random axis) and a translation (in a random direction) proportional
to it, per mode and perturbation size.

Runs the ``gsffs localize`` refinement (Localizer, cpu profile) on a trained run and reports,
per mode and perturbation, the median rotation / relative translation error after refinement
and the share of queries that end within 2 deg / 2 % of the scene distance (and within
5 deg / 5 %). The perturbations are seeded per query, so every mode sees the same starts.
``--search off fallback`` runs each row without the search and with it where the
refinement did not end "ok" (``LocalizeConfig.search``; "always": before every refinement).
Per row also: how many queries report "ok", how many of those ended farther than 5 deg / 5 %
(a wrong "ok"), and the confidences of the queries that converged and of those that did
not. Writes JSON + a markdown table.

    python benchmarks/convergence_basin.py --run RUN [--data PATH] [--downscale 8]
        [--modes feature privacy] [--degrees 5 10 20] [--shift-per-degree 0.01]
        [--search off fallback always] [--threads 2]
        [--json benchmarks/results/convergence_basin_fox.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from common import add_trained_run_arguments, open_trained_run, write_report

ROOT = Path(__file__).resolve().parents[1]


def perturbed(w2c: np.ndarray, deg: float, shift: float, rng: np.random.Generator) -> np.ndarray:
    """w2c rotated by ``deg`` about a random axis and moved by ``shift`` (scene units) in a
    random direction, both applied on the left (in the camera frame)."""
    import torch

    from gsffs.geometry import se3_exp

    axis, direction = rng.normal(size=3), rng.normal(size=3)
    xi = np.concatenate(
        [
            direction / np.linalg.norm(direction) * shift,
            axis / np.linalg.norm(axis) * math.radians(deg),
        ]
    )
    return se3_exp(torch.as_tensor(xi)).numpy() @ w2c


def run(args: argparse.Namespace) -> dict:
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import Localizer

    scene, model = open_trained_run(args)
    queries = scene.split("query")
    rows = []
    for mode in args.modes:
        for search in args.search:
            cfg = dataclasses.replace(LOCALIZE_PROFILES["cpu"], search=search)
            loc = Localizer(model, scene, mode, cfg, n_threads=args.threads)
            for deg in args.degrees:
                rows.append(_row(loc, scene, queries, mode, search, deg, args.shift_per_degree))
    return {
        "data": os.path.relpath(args.data, ROOT),  # as the command gives it, not this machine's
        "downscale": args.downscale,
        "run": str(args.run),
        "threads": args.threads,
        "queries": len(queries),
        "command": ["python", "benchmarks/convergence_basin.py", *sys.argv[1:]],
        "rows": rows,
    }


def _row(loc, scene, queries, mode: str, search: str, deg: float, per_degree: float) -> dict:
    from gsffs.geometry import rotation_error_deg, translation_error

    shift = per_degree * deg * loc.distance
    t0 = time.perf_counter()
    errors, statuses, confidences = [], [], []
    for k, i in enumerate(queries):
        gt = scene.w2c[i]
        init = perturbed(gt, deg, shift, np.random.default_rng([int(deg * 1000), k]))
        best, info = loc.localize(i, [init])
        errors.append(
            (rotation_error_deg(best.w2c, gt), translation_error(best.w2c, gt) / loc.distance)
        )
        statuses.append(info["status"])
        confidences.append(info["confidence"])
    e = np.array(errors)
    near = (e[:, 0] < 2) & (e[:, 1] < 0.02)
    far = ~((e[:, 0] < 5) & (e[:, 1] < 0.05))
    ok = np.array([s == "ok" for s in statuses])
    conf = np.array([np.nan if c is None else c for c in confidences])
    row = {
        "mode": mode,
        "search": search,
        "start_deg": deg,
        "start_t_rel": shift / loc.distance,
        "median_r_deg": float(np.median(e[:, 0])),
        "median_t_rel": float(np.median(e[:, 1])),
        "within_2": float(np.mean(near)),
        "within_5": float(np.mean(~far)),
        "ok": int(ok.sum()),
        "ok_but_far": int((ok & far).sum()),  # a wrong "ok": the status must catch these
        "far_not_ok": int((~ok & far).sum()),
        "confidence_converged": [float(c) for c in conf[near]],
        "confidence_far": [float(c) for c in conf[far]],
        "seconds_per_query": (time.perf_counter() - t0) / len(queries),
        "r_deg": e[:, 0].tolist(),
        "t_rel": e[:, 1].tolist(),
        "status": statuses,
    }
    print(
        f"[basin] {mode} search {search} {deg:g} deg / {100 * row['start_t_rel']:.0f} %: "
        f"median {row['median_r_deg']:.2f} deg / {100 * row['median_t_rel']:.2f} %, within "
        f"2 deg / 2 %: {100 * row['within_2']:.0f} %, ok {row['ok']} (far {row['ok_but_far']}), "
        f"{row['seconds_per_query']:.1f} s / query",
        flush=True,
    )
    return row


def markdown(report: dict) -> str:
    lines = [
        f"Convergence basin: {report['data']} at 1/{report['downscale']:g}, "
        f"{report['queries']} queries, localization profile cpu, {report['threads']} thread(s); "
        "starts = true pose rotated about a random axis and moved in a random direction. "
        "search: off (refinement from the start only), fallback (the search where that did "
        "not end ok; the cpu profile's), always. ok: queries whose status is ok; in brackets "
        "those of them that ended farther than 5 deg / 5 %.",
        "",
        f"Command: `{' '.join(report.get('command', []))}`",
        "",
        "| mode | search | start (deg / % of scene dist) | median R after (deg) "
        "| median t after (%) | within 2 deg / 2 % | within 5 deg / 5 % "
        "| ok (of them > 5 deg / 5 %) | confidence: converged / far (median) | s / query |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def med(values: list) -> str:
        return f"{np.median(values):.2f}" if values else "-"

    for r in report["rows"]:
        lines.append(
            f"| {r['mode']} | {r['search']} | {r['start_deg']:g} / {100 * r['start_t_rel']:.0f} "
            f"| {r['median_r_deg']:.2f} | {100 * r['median_t_rel']:.2f} "
            f"| {100 * r['within_2']:.0f} % | {100 * r['within_5']:.0f} % "
            f"| {r['ok']} ({r['ok_but_far']}) "
            f"| {med(r['confidence_converged'])} / {med(r['confidence_far'])} "
            f"| {r['seconds_per_query']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_trained_run_arguments(ap)
    ap.add_argument("--modes", nargs="+", default=["feature", "privacy"])
    ap.add_argument("--degrees", nargs="+", type=float, default=[5.0, 10.0, 20.0])
    ap.add_argument(
        "--search", nargs="+", choices=["off", "fallback", "always"], default=["off", "fallback"]
    )
    ap.add_argument(
        "--shift-per-degree",
        type=float,
        default=0.01,
        help="translation per degree of rotation, as a fraction of the scene distance",
    )
    ap.add_argument(
        "--json", type=Path, default=ROOT / "benchmarks" / "results" / "convergence_basin_fox.json"
    )
    args = ap.parse_args()
    t0 = time.perf_counter()
    report = run(args)
    report["total_seconds"] = time.perf_counter() - t0
    write_report(args.json, report, markdown(report))


if __name__ == "__main__":
    main()
