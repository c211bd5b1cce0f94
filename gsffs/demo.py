"""`gsffs demo`: the whole pipeline on the embedded room scene, in one command.

1. generate the room (RGB + metric depth along a camera loop; queries between mapping views);
2. train the cpu profile end to end (geometry phase, then the joint feature phase);
3. export the private scene (geometry + labels only);
4. localize every query from retrieval with GSFFs-PR Feature and GSFFs-PR Privacy;
5. evaluate against the ground truth, print a results table, and write renders, plots and
   the pose files to the output folder.

``--quick`` is the same pipeline on a smaller room with fewer iterations (the test suite runs
it); its numbers are a smoke test, not a benchmark.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path

from gsffs.atomic import write_json_atomic, write_text_atomic
from gsffs.configs import apply_overrides
from gsffs.data import load_scene
from gsffs.data.synthetic_room import ROOMS, generate_room
from gsffs.geometry import write_poses
from gsffs.localize.config import LOCALIZE_PROFILES
from gsffs.localize.evaluate import evaluate_poses, markdown_table, plot_cumulative
from gsffs.localize.pipeline import Localizer, initial_poses, localize_queries
from gsffs.model.query_nets import QueryNets, nets_path
from gsffs.model.scene_file import MapViews, PrivateScene, SceneModel, export_private
from gsffs.train.config import TRAIN_PROFILES
from gsffs.train.nvs import render_split
from gsffs.train.trainer import Trainer


def run_demo(out: str | Path, quick: bool = False, seed: int = 0, progress: bool = True) -> dict:
    """Run the demo into ``out``; returns the results (also written to out/results.json)."""
    size = "quick" if quick else "full"
    out = Path(out)
    t_start = time.perf_counter()
    say = print if progress else (lambda *a, **k: None)

    scene_dir = out / "scene"
    if not (scene_dir / "transforms.json").is_file():
        say(f"[demo] 1/5 generating the room scene -> {scene_dir}")
        generate_room(scene_dir, dataclasses.replace(ROOMS[size], seed=seed), progress=progress)
    scene = load_scene(scene_dir)

    say("[demo] 2/5 training (geometry phase, then the joint feature phase)")
    cfg = apply_overrides(TRAIN_PROFILES[f"room-{size}"], {"seed": seed})
    run_dir = out / "run"
    t0 = time.perf_counter()
    Trainer(scene, cfg, run_dir).train(resume=True, progress=progress)
    train_s = time.perf_counter() - t0
    model = SceneModel.load(run_dir)

    say("[demo] 3/5 exporting the private scene")
    private_path = out / "private_scene.safetensors"
    storage = export_private(model, private_path, MapViews.from_scene(scene))
    private = PrivateScene.load(private_path)
    nets = QueryNets.load(storage["nets_path"])  # the client's part: query image -> labels

    say("[demo] 4/5 localizing the queries (retrieval, then refinement)")
    queries = scene.split("query")
    loc_cfg = LOCALIZE_PROFILES["cpu"]
    truth = {scene.names[i]: scene.w2c[i] for i in queries}
    distance = scene.scale_facts()["median_camera_distance"]
    reports, timings = {}, {}
    starts = None
    for mode, rep, rep_nets in (("feature", model, None), ("privacy", private, nets)):
        localizer = Localizer(rep, scene, mode, loc_cfg, nets=rep_nets)
        if starts is None:
            starts = initial_poses(localizer, queries)
            init = {scene.names[i]: starts[i][0] for i in queries}
            write_poses(out / "poses_retrieval.txt", init)
            reports["retrieval"] = evaluate_poses(init, truth, True, distance)
        poses, records = localize_queries(localizer, queries, starts, progress=progress)
        write_poses(out / f"poses_{mode}.txt", poses)
        write_json_atomic(out / f"poses_{mode}.json", {"mode": mode, "queries": records})
        name = "GSFFs-PR Feature" if mode == "feature" else "GSFFs-PR Privacy"
        reports[name] = evaluate_poses(poses, truth, True, distance)
        timings[name] = sum(r["seconds"] for r in records) / max(len(records), 1)

    say("[demo] 5/5 writing renders, plots and the report")
    render_split(model, scene, queries[:2], out / "renders")  # RGB, depth, feature strips
    plot_cumulative(reports, out / "errors.png")
    table = markdown_table(reports)
    mib = 1024 * 1024
    lines = [
        table,
        "",
        "| method | seconds per query |",
        "| --- | --- |",
        *[f"| {k} | {v:.1f} |" for k, v in timings.items()],
        "",
        f"model sizes: full scene {storage['full_scene_bytes'] / mib:.2f} MiB; private scene "
        f"{storage['private_scene_bytes'] / mib:.2f} MiB (geometry + labels "
        f"{storage['private_geometry_and_labels_bytes'] / mib:.2f} MiB; its query-side nets, "
        f"for the clients, {storage['nets_bytes'] / mib:.2f} MiB apart); "
        f"{storage['num_gaussians']} Gaussians",
        f"training: {train_s:.0f} s; total: {time.perf_counter() - t_start:.0f} s",
    ]
    text = "\n".join(lines)
    write_text_atomic(out / "results.md", text + "\n")
    results = {
        "quick": quick,
        "reports": {
            k: {kk: vv for kk, vv in v.items() if kk != "per_query"} for k, v in reports.items()
        },
        "seconds_per_query": timings,
        "storage": storage,
        "train_seconds": train_s,
        "total_seconds": time.perf_counter() - t_start,
    }
    write_json_atomic(out / "results.json", results)
    say("")
    say(text)
    say(
        f"\n[demo] outputs in {out}: results.md, results.json, errors.png, poses_*.txt, "
        "renders/, run/"
    )
    return json.loads(json.dumps(results, default=str))


def warm_up(progress: bool = True) -> float:
    """Compile the CPU kernels once, so that no later run waits for them (numba caches the
    machine code beside the sources; ``setup.sh`` calls this): the tiny room trained for a
    few iterations of both phases with GoF renders (the cpu profile's mode; the joint phase's
    coarse grid renders EWA), its private scene exported, and one query refined in each mode.
    float32, as every run is (the float64 variants serve the tests' gradient checks). Returns
    the seconds it took."""
    say = print if progress else (lambda *a, **k: None)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gsffs_warm_up_") as tmp:
        root = Path(tmp)
        generate_room(root / "scene", ROOMS["tiny"], progress=False)
        scene = load_scene(root / "scene")
        say("[warm-up] training the tiny room for a few iterations")
        overrides = {"geometry.render_mode": "gof", "geometry.iterations": 25}
        cfg = apply_overrides(TRAIN_PROFILES["room-tiny"], {**overrides, "total_iterations": 30})
        Trainer(scene, cfg, root / "run").train(progress=False)
        model = SceneModel.load(root / "run")
        export_private(model, root / "private.safetensors", MapViews.from_scene(scene))
        private = PrivateScene.load(root / "private.safetensors")
        nets = QueryNets.load(nets_path(root / "private.safetensors"))
        steps = {"coarse_steps": 2, "fine_steps": 2, "photometric_steps": 2, "search": "off"}
        loc_cfg = apply_overrides(LOCALIZE_PROFILES["cpu"], steps)
        i = scene.split("query")[0]
        for mode, rep in (("feature", model), ("privacy", private), ("photometric", model)):
            say(f"[warm-up] localizing a query ({mode})")
            localizer = Localizer(rep, scene, mode, loc_cfg, nets=nets if rep is private else None)
            localizer.localize(i, initial_poses(localizer, [i])[i])
    seconds = time.perf_counter() - t0
    say(f"[warm-up] done in {seconds:.0f} s")
    return seconds
