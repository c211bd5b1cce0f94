"""Pose evaluation as hloc / pixloc report it (docs/method.md §4).

Per query: translation error = distance between camera centers (scene units; cm where the
scene is metric; and relative to the median camera-to-scene distance), rotation error =
arccos((trace(R_gt^T R) - 1) / 2) in degrees. A query without an estimate counts as
infinitely wrong: it fails every threshold and is +inf in the medians.

Recall thresholds: metric scenes use 5 cm / 5 deg and the hloc ladder (1 cm, 1 deg) ...
(5 m, 10 deg). Non-metric scenes have no centimetres: there the ladder's translation
thresholds are fractions of the median camera-to-scene distance (``RELATIVE_LADDER``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from gsffs.atomic import save_figure_atomic
from gsffs.geometry.pose_error import rotation_error_deg, translation_error

METRIC_LADDER = [
    (0.01, 1.0),
    (0.02, 2.0),
    (0.03, 3.0),
    (0.05, 5.0),
    (0.25, 2.0),
    (0.5, 5.0),
    (5.0, 10.0),
]
LOG_FLOOR = 1e-4  # the error curves' smallest value (cm, % or deg)
RELATIVE_LADDER = [(0.005, 0.5), (0.01, 1.0), (0.02, 2.0), (0.05, 5.0), (0.1, 10.0)]


def match_names(
    estimates: Mapping[str, np.ndarray], names: list[str], source: str | Path
) -> tuple[dict[str, np.ndarray], list[str]]:
    """Key the estimates by the scene's image names -> (estimates by scene name, notes).

    An estimate matches a name exactly, or else by its path ending where that is unambiguous
    (``0001.jpg`` or ``/abs/path/images/0001.jpg`` for ``images/0001.jpg``). Raises
    InputError (naming ``source``) when the file holds no pose or no estimate matches any
    name: scoring such a file would report a valid-looking 0/N run.
    """
    from gsffs.errors import InputError

    if not estimates:
        raise InputError("the pose file holds no poses", source)
    wanted = set(names)
    out = {n: w2c for n, w2c in estimates.items() if n in wanted}
    parts = {n: Path(n).parts for n in names}
    by_ending = []
    for est_name, w2c in estimates.items():
        if est_name in wanted:
            continue
        e = Path(est_name).parts
        hits = [
            n for n, p in parts.items()
            if n not in out and (p[-len(e):] == e or e[-len(p):] == p)
        ]  # fmt: skip
        if len(hits) == 1:
            out[hits[0]] = w2c
            by_ending.append((est_name, hits[0]))
    if not out:
        raise InputError(
            f"none of its {len(estimates)} poses names an image of the evaluated split "
            f"(first: {next(iter(estimates))!r}; the split's names look like {names[0]!r})"
            if names
            else "the evaluated split has no images",
            source,
        )
    notes = []
    if by_ending:
        a, b = by_ending[0]
        notes.append(
            f"{len(by_ending)} pose(s) matched by the end of their name (e.g. {a!r} -> {b!r})"
        )
    extra = len(estimates) - len(out)
    if extra:
        notes.append(f"{extra} pose(s) name no image of the evaluated split (ignored)")
    return out, notes


def evaluate_poses(
    estimates: Mapping[str, np.ndarray],
    ground_truth: Mapping[str, np.ndarray],
    metric: bool,
    scene_distance: float,
) -> dict:
    """Errors of ``estimates`` against ``ground_truth`` for every ground-truth query.

    ``scene_distance``: the median camera-to-scene distance (Scene.scale_facts()), for the
    relative translation error. Estimates for names not in ``ground_truth`` are ignored (and
    counted in ``num_extra``).
    """
    names = list(ground_truth)
    per_query = []
    for name in names:
        est = estimates.get(name)
        if est is None:
            per_query.append({"name": name, "found": False, "t_err": np.inf, "r_err": np.inf})
            continue
        t = float(translation_error(np.asarray(est), np.asarray(ground_truth[name])))
        r = float(rotation_error_deg(np.asarray(est), np.asarray(ground_truth[name])))
        per_query.append({"name": name, "found": True, "t_err": t, "r_err": r})
    t_err = np.array([q["t_err"] for q in per_query])
    r_err = np.array([q["r_err"] for q in per_query])
    rel = t_err / scene_distance
    for q, tr in zip(per_query, rel, strict=True):
        q["t_rel"] = float(tr)
        if metric:
            q["t_err_cm"] = q["t_err"] * 100
    report: dict = {
        "num_queries": len(names),
        "num_found": int(sum(q["found"] for q in per_query)),
        "num_extra": len(set(estimates) - set(names)),
        "metric": metric,
        "scene_distance": scene_distance,
        "median_t_err": _median(t_err),
        "median_t_rel": _median(rel),
        "median_r_err_deg": _median(r_err),
        "per_query": per_query,
    }
    if metric:
        report["median_t_err_cm"] = report["median_t_err"] * 100
        report["recall_5cm_5deg"] = _recall(t_err, r_err, 0.05, 5.0)
        report["ladder"] = [
            {
                "t": t,
                "r_deg": r,
                "label": f"{t * 100:g}cm/{r:g}deg",
                "recall": _recall(t_err, r_err, t, r),
            }
            for t, r in METRIC_LADDER
        ]
    else:
        report["ladder"] = [
            {
                "t_rel": t,
                "r_deg": r,
                "label": f"{t * 100:g}%/{r:g}deg",
                "recall": _recall(rel, r_err, t, r),
            }
            for t, r in RELATIVE_LADDER
        ]
    return report


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if len(x) else float("nan")


def _recall(t_err: np.ndarray, r_err: np.ndarray, t_max: float, r_max: float) -> float:
    if len(t_err) == 0:
        return float("nan")
    return float(np.mean((t_err <= t_max) & (r_err <= r_max)))


def markdown_table(reports: Mapping[str, dict]) -> str:
    """One row per method: medians, recalls of the ladder."""
    first = next(iter(reports.values()))
    metric = first["metric"]
    ladder_labels = [step["label"] for step in first["ladder"]]
    head = [
        "method",
        "found",
        "median t (cm)" if metric else "median t",
        "median t / scene dist",
        "median R (deg)",
    ]
    show_5cm = metric and "5cm/5deg" not in ladder_labels  # the metric ladder already has it
    if show_5cm:
        head.append("5cm/5deg")
    head += ladder_labels
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name, r in reports.items():
        t = r["median_t_err_cm"] if metric else r["median_t_err"]
        row = [
            name,
            f"{r['num_found']}/{r['num_queries']}",
            f"{t:.3g}",
            f"{r['median_t_rel'] * 100:.2f}%",
            f"{r['median_r_err_deg']:.3g}",
        ]
        if show_5cm:
            row.append(f"{r['recall_5cm_5deg'] * 100:.1f}%")
        row += [f"{step['recall'] * 100:.1f}%" for step in r["ladder"]]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_cumulative(reports: Mapping[str, dict], path: str | Path) -> None:
    """Cumulative distributions of translation and rotation errors, one curve per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, r in reports.items():
        n = r["num_queries"]
        metric = r["metric"]
        t = np.sort([q["t_err_cm"] if metric else q["t_rel"] * 100 for q in r["per_query"]])
        rot = np.sort([q["r_err"] for q in r["per_query"]])
        frac = np.arange(1, n + 1) / max(n, 1)
        # A log axis cannot show an exact 0 (a perfect estimate): draw it at the floor.
        t, rot = np.maximum(t, LOG_FLOOR), np.maximum(rot, LOG_FLOOR)
        axes[0].step(t, frac, where="post", label=name)
        axes[1].step(rot, frac, where="post", label=name)
    first = next(iter(reports.values()))
    axes[0].set_xlabel(
        "translation error (cm)" if first["metric"] else "translation error (% of scene distance)"
    )
    axes[1].set_xlabel("rotation error (deg)")
    for ax in axes:
        ax.set_ylabel("fraction of queries")
        ax.set_xscale("log")
        ax.set_ylim(0, 1)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    try:
        save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
