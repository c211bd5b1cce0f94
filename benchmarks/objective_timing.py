"""Per-evaluation time of the refinement objectives on fox (forward + backward), per mode and
level: the median of 12 at the first query's retrieved start (cpu profile, 2 threads).

Run it from two code trees in alternation to compare them on this noisy machine, e.g. a
git worktree of an older commit: ``PYTHONPATH=<tree> python benchmarks/objective_timing.py``.
Prints one JSON line (the code tree it ran and the ms per level).
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    import torch

    import gsffs
    from gsffs.data import load_scene
    from gsffs.localize.config import LOCALIZE_PROFILES
    from gsffs.localize.pipeline import Localizer, initial_poses
    from gsffs.model.scene_file import load_model
    from gsffs.threads import set_threads

    set_threads(2)
    run = sys.argv[1] if len(sys.argv) > 1 else str(ROOT / "runs" / "fox")
    model = load_model(run)
    scene = load_scene(str(ROOT.parent / "shared" / "data" / "fox"), downscale=8)
    res = {"code": str(Path(gsffs.__file__).parent)}
    for mode in ("feature", "privacy"):
        loc = Localizer(model, scene, mode, LOCALIZE_PROFILES["cpu"], n_threads=2)
        q = scene.split("query")[0]
        start = initial_poses(loc, [q])[q][0]
        w2c = torch.as_tensor(start, dtype=torch.float32)
        for level in loc.levels(q, scene.load_image(q), start):

            def step(objective=level.objective, w2c=w2c) -> None:
                pose = w2c.clone().requires_grad_(True)
                objective(pose).backward()

            for _ in range(3):
                step()
            times = []
            for _ in range(12):
                t0 = time.perf_counter()
                step()
                times.append(time.perf_counter() - t0)
            res[f"{mode} {level.name} ms"] = 1e3 * statistics.median(times)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
