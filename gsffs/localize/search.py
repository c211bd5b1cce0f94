"""A search before the refinement: score many candidate poses at the coarse level, keep a few.

Gradient refinement converges from ~10 deg / 10 % off (benchmarks/results/
convergence_basin_fox.md); a retrieved mapping camera can be farther than that (a sparse ring
of mapping views ~30 deg apart). A coarse render is cheap, so before refining, each start is
expanded into candidates that cover the errors retrieval makes, and the coarse objective
(forward renders only) ranks them:

* the start itself;
* **look** rotations about the camera center (the camera points elsewhere): pitch x yaw on
  the grid {0, +-``angles``}, roll by +-the smallest angle;
* **orbit** rotations about the point the camera looks at, ``distance`` ahead (the camera
  moves around the object and keeps looking at it: what a neighbouring view of an
  object-centric capture is): pitch x yaw on the same grid;
* **dolly** moves along the optical axis by +-``shift`` of the distance;
* poses **between** the start and its nearest mapping cameras (rotation halfway by slerp,
  center halfway), where the pipeline knows the mapping cameras.

The search knows no renderer: it takes the coarse objective as a closure, like refinement.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from gsffs.geometry.conventions import camera_center
from gsffs.geometry.pose_error import rotation_error_deg
from gsffs.geometry.so3 import so3_exp, so3_log
from gsffs.localize.refine import Objective

ANGLES_DEG = (15.0, 30.0)
SHIFT = 0.1  # dolly, fraction of the scene distance


def _rotation(axis: int, deg: float) -> np.ndarray:
    w = torch.zeros(3, dtype=torch.float64)
    w[axis] = math.radians(deg)
    return so3_exp(w).numpy()


def _pose(rot: np.ndarray, center: np.ndarray) -> np.ndarray:
    w2c = np.eye(4)
    w2c[:3, :3] = rot
    w2c[:3, 3] = -rot @ center
    return w2c


def candidate_poses(
    w2c: np.ndarray,
    distance: float,
    angles: tuple[float, ...] = ANGLES_DEG,
    shift: float = SHIFT,
) -> list[np.ndarray]:
    """``w2c`` (OpenCV world-to-camera) and its look, orbit, roll and dolly neighbours
    (module docstring): look and orbit on the grid of pitch x yaw in {0, +-angles} (both at
    once: a retrieval error is rarely about one axis), roll by +-the smallest angle, dolly by
    +-``shift``; ``distance``: how far ahead the orbit's pivot lies."""
    rot = np.asarray(w2c, dtype=np.float64)[:3, :3]
    center = camera_center(w2c)
    forward = rot[2]  # the optical axis in world coordinates
    pivot = center + distance * forward
    out = [np.asarray(w2c, dtype=np.float64)]
    steps = [0.0] + [sign * a for a in angles for sign in (1.0, -1.0)]
    for pitch in steps:
        for yaw in steps:
            if pitch == 0.0 and yaw == 0.0:
                continue
            delta = _rotation(1, yaw) @ _rotation(0, pitch)  # about the camera's y, then x
            out.append(_pose(delta @ rot, center))  # look: turn in place
            # orbit: the world rotation that is ``delta`` in camera axes, about the pivot
            world = rot.T @ delta.T @ rot
            out.append(_pose(rot @ world.T, pivot + world @ (center - pivot)))
    for sign in (1.0, -1.0):
        out.append(_pose(_rotation(2, sign * min(angles)) @ rot, center))  # roll
        out.append(_pose(rot, center + sign * shift * distance * forward))  # dolly
    return out


def between(w2c_a: np.ndarray, w2c_b: np.ndarray) -> np.ndarray:
    """The pose halfway from ``w2c_a`` to ``w2c_b``: rotation by slerp, center on the line."""
    ra = torch.as_tensor(w2c_a[:3, :3], dtype=torch.float64)
    rb = torch.as_tensor(w2c_b[:3, :3], dtype=torch.float64)
    # world-to-camera rotations compose on the left: R = exp(w / 2) Ra goes halfway to Rb
    half = so3_exp(0.5 * so3_log(rb @ ra.T)) @ ra
    return _pose(half.numpy(), 0.5 * (camera_center(w2c_a) + camera_center(w2c_b)))


def neighbours_between(w2c: np.ndarray, mapping_w2c: np.ndarray, count: int = 2) -> list:
    """Poses halfway between ``w2c`` and its ``count`` nearest mapping cameras (by center;
    a mapping camera at the start's own center is skipped)."""
    centers = np.stack([camera_center(m) for m in mapping_w2c])
    gaps = np.linalg.norm(centers - camera_center(w2c), axis=1)
    order = [j for j in np.argsort(gaps) if gaps[j] > 1e-9][:count]
    return [between(w2c, mapping_w2c[j]) for j in order]


def view_spacing_deg(mapping_w2c: np.ndarray) -> float:
    """How far apart the mapping cameras look: the median over the views of the rotation
    (degrees) to the nearest other view; 0 for fewer than two views. A retrieved start is
    about this far from a query that lies between two views."""
    w2c = np.asarray(mapping_w2c, dtype=np.float64)
    if len(w2c) < 2:
        return 0.0
    angles = rotation_error_deg(w2c[:, None], w2c[None, :])  # [M, M], every pair
    np.fill_diagonal(angles, np.inf)
    return float(np.median(angles.min(axis=1)))


def score(objective: Objective, poses: list[np.ndarray]) -> np.ndarray:
    """``objective`` at each pose (lower is better), forward only; +inf where it is not
    finite (nothing seen)."""
    out = np.empty(len(poses))
    with torch.no_grad():
        for n, w2c in enumerate(poses):
            value = float(objective(torch.as_tensor(w2c, dtype=torch.float32)))
            out[n] = value if math.isfinite(value) else math.inf
    return out


def best_candidates(
    objective: Objective, poses: list[np.ndarray], keep: int
) -> tuple[list[np.ndarray], np.ndarray]:
    """The ``keep`` poses with the lowest ``objective`` (best first) and every pose's score."""
    scores = score(objective, poses)
    order = np.argsort(scores, kind="stable")[:keep]
    return [poses[j] for j in order], scores


def search(
    objective: Objective,
    starts: list[np.ndarray],
    distance: float,
    mapping_w2c: np.ndarray | None = None,
    angles: tuple[float, ...] = ANGLES_DEG,
    keep: int = 2,
    rounds: int = 8,
    min_angle: float = 2.0,
) -> tuple[list[np.ndarray], dict]:
    """The ``keep`` best poses (best first) found around ``starts`` by ``objective``, and a
    record (candidates scored, the start's score, the best).

    Round 1 scores the starts' candidates at ``angles`` and the poses between each start and
    its nearest mapping cameras (``mapping_w2c``). Then a pattern search: each further round
    scores the candidates of every pose kept at the current step (first half the smallest
    angle, and half the shift); the step halves when no candidate beats the poses kept, and
    the search ends below ``min_angle`` or after ``rounds`` rounds. The grid alone leaves
    a start up to half its spacing off (and farther along roll); the pattern search walks
    the rest of the way where the objective keeps rising."""
    poses = []
    for w2c in starts:
        poses += candidate_poses(w2c, distance, angles)
        if mapping_w2c is not None:
            poses += neighbours_between(w2c, mapping_w2c)
    kept, scores = best_candidates(objective, poses, keep)
    kept_scores = np.sort(scores)[:keep]
    first, evaluated = float(scores[0]), len(poses)
    step, shift = min(angles) / 2, SHIFT / 2
    for _ in range(rounds - 1):
        if step < min_angle:
            break
        poses = [p for w2c in kept for p in candidate_poses(w2c, distance, (step,), shift)[1:]]
        found, scores = best_candidates(objective, poses, keep)
        evaluated += len(poses)
        merged = sorted(
            zip([*kept_scores, *np.sort(scores)[:keep]], range(2 * keep), strict=False)
        )[:keep]
        pool = [*kept, *found]
        improved = min(scores) < kept_scores[0]
        kept = [pool[j] for _, j in merged]
        kept_scores = np.array([v for v, _ in merged])
        if not improved:
            step, shift = step / 2, shift / 2
    return kept, {"evaluated": evaluated, "start_score": first, "best_score": float(kept_scores[0])}
