"""Feature and privacy refinement on the localization test's synthetic scene, per layout and
training seed: how much closer to the truth a perturbed pose ends (the test's 3x criterion)
and how well the refined pose aligns the image (reprojection of the Gaussian centers).

Each job builds the scene of ``tests/test_localize_pipeline.py`` (``synthetic.PIPELINE_SCENE``
with the given layout), trains it as the test does (``PIPELINE_TRAINING``, one thread, with
the given seed), exports the private scene and refines the test's six perturbed starts (5 deg,
8 % of the scene distance) in both modes with the cpu localization profile. Reports the
median error ratios before / after and the median pixel distance between the scene's Gaussian
centers projected with the refined and with the true pose: a small reprojection with a large
pose error means the image does not pin the pose (rotation against sideways shift on a
nearly planar scene). Writes JSON + a markdown table.

    python benchmarks/synthetic_refinement.py [--layouts box layers] [--seeds 0 1 2 3]
        [--workers 2] [--json benchmarks/results/synthetic_refinement.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import multiprocessing as mp
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from common import write_report

from gsffs.threads import set_threads

ROOT = Path(__file__).resolve().parents[1]


def _synthetic():
    """The tests' scene generator (tests/synthetic.py), loaded from its file: the benchmark
    measures exactly the test's scene and training."""
    spec = importlib.util.spec_from_file_location("synthetic", ROOT / "tests" / "synthetic.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _reprojection_px(means: np.ndarray, w2c: np.ndarray, gt: np.ndarray, cam) -> float:
    """Median distance (px) between the centers in front of the camera projected with w2c
    and with the true pose gt."""

    def project(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = means @ pose[:3, :3].T + pose[:3, 3]
        uv = np.stack([cam.fx * p[:, 0] / p[:, 2], cam.fy * p[:, 1] / p[:, 2]], 1)
        return uv, p[:, 2] > 0.1

    a, front_a = project(w2c)
    b, front_b = project(gt)
    keep = front_a & front_b
    return float(np.median(np.linalg.norm(a[keep] - b[keep], axis=1)))


def job(layout: str, seed: int) -> dict:

    from gsffs.configs import apply_overrides
    from gsffs.data import load_scene
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import Localizer
    from gsffs.model.query_nets import QueryNets, nets_path
    from gsffs.model.scene_file import PrivateScene, SceneModel, export_private
    from gsffs.train.config import TRAIN_PROFILES
    from gsffs.train.trainer import Trainer

    set_threads(1)
    syn = _synthetic()
    with tempfile.TemporaryDirectory(prefix="gsffs_synref_") as tmp:
        root = Path(tmp)
        data = syn.make_scene(root / "data", **{**syn.PIPELINE_SCENE, "layout": layout})
        cfg = apply_overrides(TRAIN_PROFILES["cpu"], {**syn.PIPELINE_TRAINING, "seed": seed})
        scene = load_scene(data)
        t0 = time.perf_counter()
        Trainer(scene, cfg, root / "run").train(progress=False)
        train_s = time.perf_counter() - t0
        model = SceneModel.load(root / "run")
        export_private(model, root / "private.safetensors")
        private = PrivateScene.load(root / "private.safetensors")
        nets = QueryNets.load(nets_path(root / "private.safetensors"))
        means = private.means.double().numpy()
        row = {"layout": layout, "seed": seed, "train_seconds": train_s}
        for mode, rep in (("feature", model), ("privacy", private)):
            cfg_loc = LOCALIZE_PROFILES["cpu"]
            loc = Localizer(
                rep, scene, mode, cfg_loc, n_threads=1, nets=nets if rep is private else None
            )
            trials = syn.perturbed_trials(loc, scene)
            errors = ("r_before", "t_before", "r_after", "t_after")
            med = {k: float(np.median([t[k] for t in trials])) for k in errors}
            reproj = [
                _reprojection_px(means, t["w2c"], scene.w2c[t["query"]], scene.cameras[t["query"]])
                for t in trials
            ]
            row[mode] = {
                "ratio_rot": med["r_before"] / med["r_after"],
                "ratio_trans": med["t_before"] / med["t_after"],
                "median_r_after_deg": med["r_after"],
                "r_after_deg": [t["r_after"] for t in trials],
                "median_reprojection_px": float(np.median(reproj)),
            }
    return row


def markdown(rows: list[dict]) -> str:
    lines = [
        "| layout | seed | train (s) | feature ratio rot / trans | privacy ratio rot / trans "
        "| privacy median error after (deg) | privacy reprojection (px) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        f, p = r["feature"], r["privacy"]
        lines.append(
            f"| {r['layout']} | {r['seed']} | {r['train_seconds']:.0f} "
            f"| {f['ratio_rot']:.1f} / {f['ratio_trans']:.1f} "
            f"| {p['ratio_rot']:.2f} / {p['ratio_trans']:.2f} "
            f"| {p['median_r_after_deg']:.2f} | {p['median_reprojection_px']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--layouts", nargs="+", default=["box", "layers"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    ap.add_argument("--workers", type=int, default=2, help="parallel jobs, one thread each")
    ap.add_argument(
        "--json", type=Path, default=ROOT / "benchmarks" / "results" / "synthetic_refinement.json"
    )
    args = ap.parse_args()
    jobs = [(lay, s) for lay in args.layouts for s in args.seeds]
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(job, lay, s) for lay, s in jobs]
        for k, fut in enumerate(as_completed(futures), 1):
            r = fut.result()
            rows.append(r)
            print(
                f"[synthetic_refinement] {k}/{len(jobs)} {r['layout']} seed {r['seed']}: "
                f"feature {r['feature']['ratio_rot']:.1f}x, privacy "
                f"{r['privacy']['ratio_rot']:.2f}x / {r['privacy']['ratio_trans']:.2f}x "
                f"(elapsed {time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    rows.sort(key=lambda r: (args.layouts.index(r["layout"]), r["seed"]))
    write_report(args.json, {"workers": args.workers, "rows": rows}, markdown(rows))


if __name__ == "__main__":
    main()
