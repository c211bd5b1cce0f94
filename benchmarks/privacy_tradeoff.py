"""Privacy against accuracy: how much the private scene's labels leak, against how well they
localize, for variants of what the scene keeps (issue 19, item 3).

A variant is a set of held-out runs and the label levels their private scenes keep
(``export_private(levels=...)``): both levels (the default), the coarse level alone, the fine
level alone, or runs trained with fewer classes (``--set features.num_classes=8``). For each
variant:

* the attack of ``gsffs privacy-audit`` (gsffs.audit.protocol.run_audit, held-out scenes,
  the corpus given) on the label renders and on the client's 2D segmentation, which carry the
  kept levels only: PSNR / SSIM and dB over the constant image;
* privacy localization of each run's queries from its private file alone (label retrieval,
  the cpu profile): median rotation / translation error, share within 2 deg / 2 %.

Usage (the room family of `gsffs privacy-audit --out AUDIT`; repeat --variant):

    python benchmarks/privacy_tradeoff.py --corpus AUDIT/scenes/room_seed{1..8}/scene \
        --variant "34 classes, coarse + fine" coarse,fine AUDIT/scenes/room_seed{0,9}/run \
        --variant "34 classes, coarse only" coarse AUDIT/scenes/room_seed{0,9}/run \
        --out benchmarks/results/privacy_tradeoff_rooms.json

On real scenes, which have no held-out family to attack, ``--kinds ''`` measures the
localization side alone:

    python benchmarks/privacy_tradeoff.py --kinds '' --variant "coarse + fine" coarse,fine \
        runs/fox runs/dino --variant "fine only" fine runs/fox runs/dino ...
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import repo_relative, write_report  # noqa: E402


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def localize_private(run: Path, levels: list[str], out: Path, threads: int) -> dict:
    """Privacy localization of ``run``'s queries from its private file (``levels`` kept)."""
    from gsffs.data import load_scene
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.evaluate import evaluate_poses
    from gsffs.localize.pipeline import Localizer, initial_poses, localize_queries
    from gsffs.model.query_nets import QueryNets, nets_path
    from gsffs.model.scene_file import MapViews, PrivateScene, SceneModel, export_private

    out.mkdir(parents=True, exist_ok=True)
    model = SceneModel.load(run)
    scene = load_scene(model.meta["data"], downscale=model.downscale)
    private_file = out / f"{_slug(repo_relative(run))}_private.safetensors"
    export_private(model, private_file, MapViews.from_scene(scene), levels=levels)
    private = PrivateScene.load(private_file)
    nets = QueryNets.load(nets_path(private_file))
    cfg = LOCALIZE_PROFILES["cpu"]
    loc = Localizer(private, scene, "privacy", cfg, n_threads=threads, nets=nets)
    queries = scene.split("query")
    t0 = time.perf_counter()
    starts = initial_poses(loc, queries)
    poses, records = localize_queries(loc, queries, starts, progress=False)
    seconds = (time.perf_counter() - t0) / max(len(queries), 1)
    truth = {scene.names[i]: scene.w2c[i] for i in queries}
    distance = scene.scale_facts()["median_camera_distance"]
    rep = evaluate_poses(poses, truth, bool(scene.source.get("metric", False)), distance)
    r_err = np.array([q["r_err"] for q in rep["per_query"]])  # degrees
    t_rel = np.array([q["t_rel"] for q in rep["per_query"]])
    return {
        "median_r_err_deg": float(rep["median_r_err_deg"]),
        "median_t_rel": float(rep["median_t_rel"]),
        "within_2deg_2pct": float(np.mean((r_err <= 2) & (t_rel <= 0.02))),
        "num_ok": sum(r["status"] == "ok" for r in records),
        "num_queries": len(queries),
        "seconds_per_query": seconds,
    }


def benchmark(args: argparse.Namespace) -> dict:
    from gsffs.audit.config import AUDIT_PROFILES
    from gsffs.audit.protocol import run_audit
    from gsffs.configs import apply_overrides, parse_set_args
    from gsffs.threads import set_threads

    set_threads(args.threads)
    work = Path(args.work)
    variants = []
    for name, levels_arg, *runs in args.variant:
        levels = [lv for lv in levels_arg.split(",") if lv]
        out = work / _slug(name)
        attack = {}
        if args.kinds:
            cfg = apply_overrides(
                AUDIT_PROFILES["default"],
                {"kinds": args.kinds, "private_levels": levels, "n_threads": args.threads,
                 "num_examples": 2, **parse_set_args(args.audit_set)},
            )  # fmt: skip
            print(f"[tradeoff] {name}: attack ({','.join(cfg.kinds)}) on {len(runs)} runs")
            report = run_audit([], [Path(r) for r in runs], out, cfg, progress=False,
                               corpus=args.corpus)  # fmt: skip
            attack = {
                kind: {k: s[k] for k in ("psnr", "ssim", "above_constant_db")}
                for kind, s in report["summary"].items()
            }
        print(f"[tradeoff] {name}: privacy localization")
        per_run = {repo_relative(Path(r)): localize_private(Path(r), levels, out, args.threads)
                   for r in runs}  # fmt: skip
        loc = {
            key: float(np.mean([v[key] for v in per_run.values()]))
            for key in ("median_r_err_deg", "median_t_rel", "within_2deg_2pct",
                        "seconds_per_query")
        }  # fmt: skip
        loc["num_ok"] = sum(v["num_ok"] for v in per_run.values())
        loc["num_queries"] = sum(v["num_queries"] for v in per_run.values())
        variants.append({
            "name": name, "levels": levels, "runs": [repo_relative(Path(r)) for r in runs],
            "attack": attack, "localization": loc, "localization_per_run": per_run,
            "audit": repo_relative(out / "audit.json") if attack else None,
        })  # fmt: skip
        print(f"[tradeoff] {name}: {attack} {loc}")
    return {
        "kind": "privacy_tradeoff",
        "corpus": [repo_relative(Path(c)) for c in args.corpus],
        "kinds": args.kinds,
        "command": shlex.join(["python", "benchmarks/privacy_tradeoff.py", *sys.argv[1:]]),
        "variants": variants,
    }


def table(report: dict) -> str:
    kinds = report["kinds"]
    head = [f"{k} inversion PSNR / SSIM / over constant" for k in kinds]
    head += ["privacy localization median R / t", "within 2 deg / 2 %", "ok", "s / query"]
    lines = ["| variant | " + " | ".join(head) + " |", "| --- |" + " --- |" * len(head)]
    for v in report["variants"]:
        a, loc = v["attack"], v["localization"]
        cells = [
            f"{a[k]['psnr']:.2f} / {a[k]['ssim']:.3f} / {a[k]['above_constant_db']:+.2f}"
            for k in kinds
        ]
        cells += [
            f"{loc['median_r_err_deg']:.2f} deg / {100 * loc['median_t_rel']:.2f} %",
            f"{100 * loc['within_2deg_2pct']:.0f} %",
            f"{loc['num_ok']}/{loc['num_queries']}",
            f"{loc['seconds_per_query']:.2f}",
        ]
        lines.append(f"| {v['name']} | " + " | ".join(cells) + " |")
    lines += ["", f"Command: `{report['command']}`", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--corpus", nargs="*", default=[], help="the attacker's scene folders")
    ap.add_argument(
        "--variant",
        nargs="+",
        action="append",
        required=True,
        metavar="NAME LEVELS RUN",
        help="a name, the kept levels (coarse,fine | coarse | fine) and the held-out runs",
    )
    ap.add_argument(
        "--kinds",
        type=lambda s: [k for k in s.split(",") if k],
        default=["labels", "segmentation"],
        help="what the attack inverts; empty (--kinds '') for privacy localization alone",
    )
    ap.add_argument("--audit-set", nargs="*", default=[], help="audit config overrides")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", default="runs/privacy_tradeoff", help="audits and private files")
    ap.add_argument("--out", default=None, help="JSON report (a .md table beside it)")
    args = ap.parse_args()
    if args.kinds and not args.corpus:
        ap.error("the attack needs --corpus (or --kinds '' for localization alone)")
    for v in args.variant:
        if len(v) < 3:
            ap.error(f"--variant needs NAME LEVELS RUN..., got {v}")
    report = benchmark(args)
    write_report(args.out, report, table(report))


if __name__ == "__main__":
    main()
