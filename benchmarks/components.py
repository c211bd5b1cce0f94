"""Speed of the feature-field components on this machine (issue: feature fields).

Times, best of N in one run: the 2D encoders at 135x240 (forward; forward+backward), the
triplane covariance-kernel encoding (numba vs torch grid_sample) for 50k / 100k Gaussians at
R = 256 / 1024, and spectral clustering of 100k points into K = 34. Writes JSON + markdown.

    python benchmarks/components.py [--json benchmarks/results/components.json] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from gsffs.threads import set_threads

ROOT = Path(__file__).resolve().parents[1]


def best(fn, repeat: int) -> float:
    fn()  # warm-up (numba compile, allocator)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * min(times)


def main() -> int:
    from gsffs.model.encoders import FeatureEncoders
    from gsffs.model.prototypes import cluster_points
    from gsffs.model.triplane import SceneBox, TriplaneField

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "components.json"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch/numba threads (0 = all)")
    args = ap.parse_args()
    if args.threads:
        set_threads(args.threads)
    rows = []
    torch.manual_seed(0)
    enc = FeatureEncoders()
    image = torch.rand(1, 3, 135, 240)
    with torch.no_grad():
        rows.append(
            {"what": "encoders forward, 135x240", "ms": best(lambda: enc(image), args.repeat)}
        )

    def enc_step():
        out = enc(image)
        sum(v.square().mean() for v in out.values()).backward()

    rows.append({"what": "encoders forward+backward, 135x240", "ms": best(enc_step, args.repeat)})
    print(rows[-1], flush=True)
    for n in (50_000, 100_000):
        means = torch.rand(n, 3) * 2 - 1
        scales = torch.exp(torch.randn(n, 3) * 0.5 - 4.0)
        quats = torch.randn(n, 4)
        for res in (256, 1024):
            for backend in ("numba", "torch"):
                field = TriplaneField(
                    SceneBox.from_points(means), resolution=res, dim=16, backend=backend
                )
                m = means.clone().requires_grad_()

                def step(field=field, m=m, cov=(scales, quats)):
                    field.zero_grad()
                    field(m, cov).square().sum().backward()

                with torch.no_grad():
                    fwd = best(lambda f=field, x=means, c=(scales, quats): f(x, c), args.repeat)
                rows.append({"what": f"triplane {backend} N={n} R={res} forward", "ms": fwd})
                rows.append(
                    {
                        "what": f"triplane {backend} N={n} R={res} forward+backward",
                        "ms": best(step, args.repeat),
                    }
                )
                print(rows[-2], rows[-1], flush=True)
    pts = np.random.default_rng(0).random((100_000, 3))
    t0 = time.perf_counter()
    cluster_points(pts, 34)
    rows.append(
        {"what": "spectral clustering 100k points, K=34", "ms": 1000 * (time.perf_counter() - t0)}
    )
    print(rows[-1], flush=True)
    meta = {"threads": torch.get_num_threads(), "torch": torch.__version__, "repeat": args.repeat}
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    md = ["| component | ms |", "| --- | --- |"] + [
        f"| {r['what']} | {r['ms']:.1f} |" for r in rows
    ]
    out.with_suffix(".md").write_text(
        f"Feature-field components, {meta['threads']} threads, best of {args.repeat}; command: "
        f"`python benchmarks/components.py`\n\n" + "\n".join(md) + "\n"
    )
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
