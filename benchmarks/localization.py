"""Localization benchmark: GSFFs-PR against retrieval, Vanilla-GS and a structure-based baseline.

On a scene with a mapping / query split (any format gsffs reads), trains the cpu profile end to
end (in a subprocess, so its wall time and peak memory, VmHWM, are its own) or reuses a trained
run (--run), then localizes the query split with, in order:

* retrieval only: the pose of the top retrieved mapping image (the initial poses);
* GSFFs-PR Feature: feature alignment from those starts (full model);
* GSFFs-PR Privacy: label alignment, from the exported private scene file;
* photometric (Vanilla-GS): RGB alignment from the same starts;
* structure (SIFT + PnP): hloc-style baseline of gsffs.localize.structure, matched against the
  top-10 images of the same retrieval.

The GSFFs rows go through the pipeline API as ``gsffs localize`` does (LOCALIZE_PROFILES["cpu"],
initial_poses, localize_queries) at the model's working resolution. Every method is evaluated
with gsffs.localize.evaluate (medians, recall ladder), with seconds per query and model sizes.
Writes JSON + markdown (default benchmarks/results/localization_<scene>.{json,md}) and every
method's pose file into --out.

    python benchmarks/localization.py --data PATH [--downscale 8] [--run RUN_DIR] [--json OUT]
        [--threads N] [--workers N] [--out DIR] [--quick] [--localize-set KEY=VALUE]
        [--methods feature,privacy,...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from common import peak_rss_mib

from gsffs.threads import set_threads

ROOT = Path(__file__).resolve().parents[1]
TRAIN_RECORD = "benchmark_train.json"  # written into the run folder this benchmark trains
METHODS = ("feature", "privacy", "privacy-labels", "photometric", "structure")


def _set_threads(threads: int | None) -> int:
    import cv2
    import torch

    if threads:
        set_threads(threads)
        cv2.setNumThreads(threads)
    return torch.get_num_threads()


def train_config(downscale: float, quick: bool, overrides: list[str]):
    """The cpu profile (or, --quick, the demo's quick schedule) at ``downscale``, plus --set."""
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.train.config import TRAIN_PROFILES

    cfg = TRAIN_PROFILES["room-quick" if quick else "cpu"]
    return apply_overrides(cfg, {"image_downscale": downscale, **parse_set_args(overrides)})


def train_child(data: str, fmt: str, run: str, downscale: float, quick: bool, sets: list[str]):
    """Train end to end in this (child) process; the result record with this process's peak."""
    from gsffs.data import load_scene
    from gsffs.train.trainer import Trainer

    cfg = train_config(downscale, quick, sets)
    t0 = time.perf_counter()
    scene = load_scene(data, format=fmt, downscale=cfg.image_downscale)
    # Wall time includes loading and the SfM triangulation the trainer does for point-less scenes.
    result = Trainer(scene, cfg, run).train(progress=True)
    return {
        "train_seconds": time.perf_counter() - t0,
        "loop_seconds": result["seconds"],
        "iterations": result["iterations"],
        "gaussians": result["gaussians"],
        "peak_rss_mib": peak_rss_mib(),
        "profile": "quick (demo schedule)" if quick else "cpu",
        "downscale": cfg.image_downscale,
        "overrides": sets,
    }


def train(args: argparse.Namespace, run: Path) -> dict:
    """Train in a subprocess (its VmHWM is the training's alone); record it in the run folder."""
    cmd = [sys.executable, __file__, "--data", args.data, "--format", args.format]
    cmd += ["--downscale", str(args.downscale), "--_train", str(run)]
    if args.quick:
        cmd.append("--quick")
    for o in args.overrides:
        cmd += ["--set", o]
    env = dict(os.environ)
    if args.threads:
        env.update(OMP_NUM_THREADS=str(args.threads), NUMBA_NUM_THREADS=str(args.threads))
        cmd += ["--threads", str(args.threads)]
    print(f"[localization] training -> {run}", flush=True)
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        print(proc.stdout)
        raise SystemExit(f"training failed (exit {proc.returncode})")
    record = json.loads(line[len("RESULT ") :])
    from gsffs.atomic import write_json_atomic

    write_json_atomic(run / TRAIN_RECORD, record)
    return record


def training_of(run: Path) -> dict:
    """What a reused run says about its training: our record, else metrics.jsonl, else nulls."""
    rec = run / TRAIN_RECORD
    if rec.is_file():
        return {**json.loads(rec.read_text()), "source": str(rec)}
    metrics = run / "metrics.jsonl"
    if metrics.is_file():
        # elapsed_s restarts at each (resumed) session: add up each session's last value.
        total, last, iteration = 0.0, 0.0, None
        for ln in metrics.read_text().splitlines():
            if not ln.strip():
                continue
            r = json.loads(ln)
            if r.get("elapsed_s", 0.0) < last:
                total += last
            last, iteration = r.get("elapsed_s", 0.0), r.get("iteration")
        return {
            "train_seconds": total + last,
            "iterations": iteration,
            "peak_rss_mib": None,
            "source": f"{metrics} (training loop only, summed over sessions)",
        }
    return {"train_seconds": None, "peak_rss_mib": None, "source": None}


def _strip(report: dict) -> dict:
    return {k: v for k, v in report.items() if k != "per_query"}


def with_columns(table: str, head: list[str], rows: list[list[str]]) -> str:
    """Append columns to evaluate.markdown_table's output (rows in the same order)."""
    lines = table.splitlines()
    out = [lines[0] + " " + " | ".join(head) + " |", lines[1] + " --- |" * len(head)]
    out += [ln + " " + " | ".join(r) + " |" for ln, r in zip(lines[2:], rows, strict=True)]
    return "\n".join(out)


def structure_map_bytes(smap) -> int:
    """What a structure map stores: keypoints, descriptors, point ids per keypoint, points."""
    per_image = sum(f.xy.nbytes + f.desc.nbytes for f in smap.features.values())
    return int(per_image + sum(p.nbytes for p in smap.point_of.values()) + smap.points.nbytes)


def structure_row(args, scene, queries, feature, scfg, retrieval: str, record):
    """The SIFT + PnP row; (the pairs it matched against or None, its map's build seconds)."""
    from gsffs.atomic import write_json_atomic
    from gsffs.data import load_scene
    from gsffs.localize.structure import build_structure_map, localize_structure

    out, n, downscale = Path(args.out), len(queries), feature.model.downscale
    pairs = None
    if args.structure_retrieval == "pipeline":
        # The GSFFs starts' retrieval at the model's resolution (its top 1 is their start),
        # handed over as pairs so a --structure-downscale scene gets the very same images.
        k = scfg.top_k
        pairs = {
            scene.names[i]: [
                scene.names[feature.mapping[j]] for j in feature.retrieve(scene.load_image(i), k)
            ]
            for i in queries
        }
    sdown = downscale if args.structure_downscale is None else args.structure_downscale
    sscene = (
        scene if sdown == downscale else load_scene(args.data, format=args.format, downscale=sdown)
    )
    t0 = time.perf_counter()
    smap = build_structure_map(sscene, scfg)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = localize_structure(sscene, queries, scfg, pairs=pairs, structure_map=smap)
    wall = time.perf_counter() - t0
    write_json_atomic(
        out / "poses_structure.json",
        {"config": dataclasses.asdict(scfg), "queries": [r.record() for r in results]},
    )
    scam = sscene.cameras[queries[0]]
    record(
        "structure (SIFT + PnP)",
        {r.name: r.w2c for r in results},
        "poses_structure.txt",
        sum(r.seconds for r in results) / n,
        wall,
        structure_map_bytes(smap),
        {
            "num_ok": sum(r.status == "ok" for r in results),
            "retrieval": f"pipeline ({retrieval})" if pairs is not None else "thumbnail",
            "downscale": sdown,
            "resolution": f"{scam.width}x{scam.height}",
            "build_seconds": build_s,
            "map": smap.stats,
            "median_inliers": float(np.median([r.num_inliers for r in results])),
        },
    )

    return pairs, build_s


def benchmark(args: argparse.Namespace) -> dict:
    from gsffs.atomic import write_json_atomic, write_text_atomic
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.data import load_scene
    from gsffs.errors import InputError
    from gsffs.geometry import write_poses
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.evaluate import evaluate_poses, markdown_table
    from gsffs.localize.pipeline import Localizer, initial_poses, localize_queries
    from gsffs.localize.search import view_spacing_deg
    from gsffs.localize.structure import StructureConfig
    from gsffs.model.query_nets import QueryNets
    from gsffs.model.scene_file import MapViews, export_private, load_model

    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.run:
        run = Path(args.run)
        training = {**training_of(run), "trained_here": False}
    else:
        run = out / "run"
        training = {**train(args, run), "trained_here": True}
    threads = _set_threads(args.threads)

    model = load_model(run)
    downscale = model.downscale  # as `gsffs localize` uses by default
    scene = load_scene(args.data, format=args.format, downscale=downscale)
    queries = scene.split("query")
    if not queries or not scene.split("mapping"):
        raise InputError("the benchmark needs a mapping and a query split", args.data)
    cfg = apply_overrides(LOCALIZE_PROFILES["cpu"], parse_set_args(args.localize_set))
    truth = {scene.names[i]: scene.w2c[i] for i in queries}
    metric = bool(scene.source.get("metric", False))
    distance = scene.scale_facts()["median_camera_distance"]
    n = len(queries)

    private_path = out / "private_scene.safetensors"
    storage = export_private(model, private_path, MapViews.from_scene(scene))
    full_bytes = storage["full_scene_bytes"]
    methods: dict[str, dict] = {}
    reports: dict[str, dict] = {}

    def record(name, poses, file, sec_per_query, wall, model_bytes, extra=None) -> None:
        write_poses(out / file, poses)
        rep = evaluate_poses(poses, truth, metric, distance)
        reports[name] = rep
        methods[name] = {
            **_strip(rep),
            "per_query": rep["per_query"],
            "seconds_per_query": sec_per_query,
            "wall_seconds_per_query": wall / n,
            "model_bytes": model_bytes,
            "poses": str(out / file),
            **(extra or {}),
        }
        print(
            f"[localization] {name}: median t {rep['median_t_err']:.4g} "
            f"({rep['median_t_rel'] * 100:.2f}%), R {rep['median_r_err_deg']:.3g} deg, "
            f"{sec_per_query:.2f} s/query",
            flush=True,
        )

    worker_args = {"data": args.data, "format": args.format, "downscale": downscale}
    feature = Localizer(model, scene, "feature", cfg)
    t0 = time.perf_counter()
    starts = initial_poses(feature, queries)
    wall = time.perf_counter() - t0
    init = {scene.names[i]: starts[i][0] for i in queries}
    retrieval = "encoder" if cfg.retrieval == "auto" else cfg.retrieval
    record("retrieval", init, "poses_retrieval.txt", wall / n, wall, None, {"kind": retrieval})

    runs = [
        ("GSFFs-PR Feature", "feature", run, full_bytes),
        ("GSFFs-PR Privacy", "privacy", private_path, storage["private_scene_bytes"]),
        ("Vanilla-GS (photometric)", "photometric", run, full_bytes),
    ]
    # The privacy pipeline as deployed starts from its own retrieval, which reads no image of
    # the map (label maps rendered from the private scene): its row and the refinement from it.
    # the client's part, the query nets, turns each query image into label maps
    private_nets = QueryNets.load(storage["nets_path"])
    private_loc = Localizer(load_model(private_path), scene, "privacy", cfg, nets=private_nets)
    t0 = time.perf_counter()
    label_starts = initial_poses(private_loc, queries)
    wall = time.perf_counter() - t0
    label_init = {scene.names[i]: label_starts[i][0] for i in queries}
    record("retrieval (labels)", label_init, "poses_retrieval_labels.txt", wall / n, wall, None,
           {"kind": "labels"})  # fmt: skip
    runs.insert(
        2,
        ("GSFFs-PR Privacy, label retrieval", "privacy", private_path,
         storage["private_scene_bytes"]),
    )  # fmt: skip
    chosen = set(args.methods.split(","))
    for name, mode, model_path, size in runs:
        method = "privacy-labels" if name.endswith("label retrieval") else mode
        if method not in chosen:
            continue
        if mode == "feature":
            loc = feature
        elif mode == "privacy":  # from the exported file, not the full model in memory
            loc = private_loc
        else:
            loc = Localizer(model, scene, mode, cfg)
        run_starts = label_starts if name.endswith("label retrieval") else starts
        t0 = time.perf_counter()
        poses, recs = localize_queries(
            loc,
            queries,
            run_starts,
            args.workers,
            {
                **worker_args,
                "model": str(model_path),
                "nets": storage["nets_path"] if mode == "privacy" else None,
            },
        )
        wall = time.perf_counter() - t0
        stem = f"poses_{mode}" + ("_label_retrieval" if run_starts is label_starts else "")
        write_json_atomic(out / f"{stem}.json", {"mode": mode, "queries": recs})
        secs = sum(r["seconds"] for r in recs) / n
        statuses = [r["status"] for r in recs]
        extra = {
            "model": str(model_path),
            "num_ok": statuses.count("ok"),
            "status": {r["name"]: r["status"] for r in recs},
            "confidence": {r["name"]: r.get("confidence") for r in recs},
        }
        # Objective evaluations (renders with backward) per query and their cost, per level.
        per_level: dict[str, list] = {}
        for r in recs:
            for lv in r["levels"]:
                per_level.setdefault(lv["level"], []).append((lv["steps"], lv["ms_per_step"]))
        extra["evaluations_per_query"] = {
            lv: sum(s for s, _ in v) / n for lv, v in per_level.items()
        }
        extra["ms_per_evaluation"] = {
            lv: sum(s * ms for s, ms in v) / max(1, sum(s for s, _ in v))
            for lv, v in per_level.items()
        }
        record(name, poses, f"{stem}.txt", secs, wall, size, extra)

    scfg = StructureConfig()
    pairs, build_s = None, None
    if "structure" in chosen:
        pairs, build_s = structure_row(args, scene, queries, feature, scfg, retrieval, record)

    mib = 1024 * 1024
    rows = []
    for m in methods.values():
        ok = f"{m['num_ok']}/{n}" if "num_ok" in m else "-"
        size = "-" if m["model_bytes"] is None else f"{m['model_bytes'] / mib:.2f}"
        rows.append(
            [ok, f"{m['seconds_per_query']:.2f}", f"{m['wall_seconds_per_query']:.2f}", size]
        )
    table = with_columns(
        markdown_table(reports), ["ok", "s / query", "wall s / query", "model (MiB)"], rows
    )
    cam = scene.cameras[queries[0]]
    structure_note = "structure: not run"
    if build_s is not None:
        m = methods["structure (SIFT + PnP)"]
        structure_note = (
            f"structure: SIFT, matching, PnP at {m['resolution']}, "
            f"{'retrieval given' if pairs is not None else 'with thumbnail retrieval'}; its map "
            f"took {build_s:.1f} s to build"
        )
    tr = training
    train_s = "n/a" if tr.get("train_seconds") is None else f"{tr['train_seconds']:.0f} s"
    peak = "n/a" if tr.get("peak_rss_mib") is None else f"{tr['peak_rss_mib']:.0f} MiB"
    spacing = view_spacing_deg(feature.views.w2c)
    header = (
        f"Localization benchmark: {args.data} ({scene.source.get('format')}) at "
        f"1/{downscale:g} ({cam.width}x{cam.height}), {len(scene.split('mapping'))} mapping / "
        f"{n} query images, {'metric' if metric else 'non-metric'} (median camera-to-scene "
        f"distance {distance:.4g}). Training ({tr.get('profile', 'reused run')}): {train_s}, "
        f"peak memory {peak}. Localization profile cpu{' + demo quick steps' if args.quick else ''}"
        f", {threads} thread(s), {args.workers} worker(s); starts from {retrieval} retrieval (the "
        "label-retrieval row: from the privacy pipeline's own, which reads no mapping image).\n\n"
        f"Model sizes: full scene {full_bytes / mib:.2f} MiB, private scene "
        f"{storage['private_scene_bytes'] / mib:.2f} MiB ({storage['num_gaussians']} Gaussians). "
        "s / query: per-query time as recorded by each method (retrieval: describing the "
        "mapping images once, then the queries; GSFFs: refinement only; "
        f"{structure_note}); wall s / query: the whole call over the queries. "
        f"Refinement renders: {feature.render_mode} (the scene was trained with "
        f"{model.render_mode}); max_distortion {cfg.max_distortion:g}; search "
        f"{feature.search_policy} (setting {cfg.search!r}; mapping views "
        f"{spacing:.1f} deg apart). "
        f"Localization settings changed: {', '.join(args.localize_set) or 'none'}; "
        "ok: queries whose status is ok (the others: not_converged / stalled / diverged, "
        "per query with the confidence in the JSON).\n\n"
        f"Command: `python benchmarks/localization.py {' '.join(sys.argv[1:])}`"
    )
    report = {
        "data": args.data,
        "format": scene.source.get("format"),
        "downscale": downscale,
        "resolution": f"{cam.width}x{cam.height}",
        "num_mapping": len(scene.split("mapping")),
        "num_queries": n,
        "metric": metric,
        "scene_distance": distance,
        "run": str(run),
        "training": training,
        "localize_profile": "cpu",
        "localize_config": dataclasses.asdict(cfg),
        "render_mode": feature.render_mode,
        "trained_render_mode": model.render_mode,
        "search_policy": feature.search_policy,
        "view_spacing_deg": spacing,
        "command": ["python", "benchmarks/localization.py", *sys.argv[1:]],
        "quick": args.quick,
        "threads": threads,
        "workers": args.workers,
        "storage": storage,
        "methods": methods,
        "total_seconds": time.perf_counter() - t_start,
    }
    out_json = Path(args.json)
    write_json_atomic(out_json, report)
    write_text_atomic(out_json.with_suffix(".md"), f"{header}\n\n{table}\n")
    write_text_atomic(out / "results.md", f"{header}\n\n{table}\n")
    print(f"\n{header}\n\n{table}")
    return report


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", required=True, help="scene with a mapping / query split")
    ap.add_argument("--format", default="auto", help="scene format (default: auto)")
    ap.add_argument(
        "--downscale", type=float, default=8.0, help="training resolution = native / F (default 8)"
    )
    ap.add_argument("--run", default=None, help="reuse this trained run instead of training")
    ap.add_argument("--out", default=None, help="pose files, private scene, run (default /tmp/...)")
    ap.add_argument("--json", default=None, help="report (default benchmarks/results/...)")
    ap.add_argument("--threads", type=int, default=None, help="torch / numba / OpenCV threads")
    ap.add_argument("--workers", type=int, default=1, help="localization processes")
    ap.add_argument(
        "--structure-retrieval",
        default="pipeline",
        choices=["pipeline", "thumbnail"],
        help="retrieval of the structure baseline: the GSFFs starts' (default) or thumbnails",
    )
    ap.add_argument(
        "--structure-downscale",
        type=float,
        default=None,
        help="working resolution of the structure baseline (default: the model's)",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="training config override",
    )
    ap.add_argument(
        "--localize-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="localization config override (of the cpu profile), e.g. search=always",
    )
    ap.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"comma-separated rows to run besides retrieval (default all: {','.join(METHODS)})",
    )
    ap.add_argument("--quick", action="store_true", help="a tiny training run, for a smoke test")
    ap.add_argument("--_train", default=None, metavar="RUN", help=argparse.SUPPRESS)
    args = ap.parse_args()
    unknown = set(args.methods.split(",")) - set(METHODS)
    if unknown:
        ap.error(f"--methods: unknown {sorted(unknown)}; choose from {','.join(METHODS)}")
    if args._train:
        _set_threads(args.threads)
        rec = train_child(
            args.data, args.format, args._train, args.downscale, args.quick, args.overrides
        )
        print("RESULT " + json.dumps(rec))
        return 0
    path = Path(args.data).resolve()
    scene_name = (path.parent if path.is_file() else path).name
    tag = f"{scene_name}_quick" if args.quick else scene_name
    if args.out is None:
        args.out = f"/tmp/gsffs_bench_localization/{tag}"
    if args.json is None:
        args.json = str(ROOT / "benchmarks" / "results" / f"localization_{tag}.json")
    benchmark(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
