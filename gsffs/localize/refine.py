"""Pose refinement on SE(3) through the differentiable rasterizer (paper sec. 3.3 / 4).

The pose is a world-to-camera T updated by left multiplication, T <- exp(xi) T with
xi = (rho, theta) (METHOD_NOTES 4, MonoGS / pixloc), folded into T and reset to zero after
every Adam step. Levels run in order (coarse, then fine), each with its own objective, step
count and learning rate.

Step size. The paper's learning rates (coarse/fine 0.2/0.1 on 7-Scenes, 0.5/0.2 on
Cambridge) cannot be plain Adam rates on radians (0.2 rad = 11 degrees per step). We optimise
a scaled twist xi = STEP_UNIT * (p_rho * scene_distance, p_theta): one unit of the parameter
is 0.01 rad of rotation and 1% of the median camera-to-scene distance of translation, so one
learning rate fits both (METHOD_NOTES 3: translation gradients are 10-50x smaller than
rotation ones otherwise) and the paper's values mean ~0.1 degree steps.

Robustness: a NaN loss or a camera leaving the scene's bounds ends the level ("diverged"),
and so does a loss that has not improved on its best for ``patience`` steps ("stalled");
the best pose seen is kept and returned with a per-query status.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from gsffs.geometry.se3 import se3_exp

STEP_UNIT = 0.01

# objective(w2c [4,4] tensor, differentiable) -> scalar loss tensor
Objective = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class Level:
    name: str
    objective: Objective
    steps: int
    lr: float


@dataclass
class RefineResult:
    w2c: np.ndarray  # best pose seen, world-to-camera
    status: str  # "ok", "stalled", "diverged: ..." (of the last level run)
    initial_loss: float
    final_loss: float
    levels: list[dict] = field(default_factory=list)  # per level: steps, ms_per_step, losses


def refine_pose(
    w2c_init: np.ndarray,
    levels: list[Level],
    scene_distance: float,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    patience: int = 40,
    on_step: Callable[[str, int, float], None] | None = None,
) -> RefineResult:
    """Refine ``w2c_init`` level by level; see the module docstring.

    ``on_step(level name, step, loss)`` is called after every step (progress display).
    """
    base = torch.as_tensor(np.asarray(w2c_init), dtype=torch.float32).clone()
    scale = torch.tensor([scene_distance] * 3 + [1.0] * 3) * STEP_UNIT
    best_pose = base.clone()
    initial_loss = math.nan
    status = "ok"
    records = []
    for level in levels:
        param = torch.zeros(6, requires_grad=True)
        opt = torch.optim.Adam([param], lr=level.lr)
        level_best, since_best = math.inf, 0
        losses: list[float] = []
        status = "ok"
        t0 = time.perf_counter()
        steps = 0
        for _ in range(level.steps):
            pose = se3_exp(param * scale) @ base
            loss = level.objective(pose)
            value = float(loss.detach())
            steps += 1
            if not math.isfinite(value):
                status = "diverged: non-finite loss"
                break
            losses.append(value)
            if on_step is not None:
                on_step(level.name, steps, value)
            if math.isnan(initial_loss):
                initial_loss = value
            if value < level_best:
                level_best, since_best = value, 0
                best_pose = pose.detach().clone()
            else:
                since_best += 1
                if since_best >= patience:
                    status = "stalled"
                    break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():
                base = _orthonormalise(se3_exp(param * scale) @ base)
                param.zero_()
            if bounds is not None and not _inside(base, bounds):
                status = "diverged: camera left the scene bounds"
                break
        elapsed = time.perf_counter() - t0
        records.append(
            {
                "level": level.name,
                "steps": steps,
                "ms_per_step": 1000 * elapsed / max(steps, 1),
                "first_loss": losses[0] if losses else math.nan,
                "best_loss": level_best,
                "status": status,
            }
        )
        # The next level starts from the best pose of this one (the level's objective chose it).
        base = best_pose.clone()
    final = records[-1]["best_loss"] if records else math.nan
    return RefineResult(best_pose.double().numpy(), status, initial_loss, final, records)


def _orthonormalise(pose: torch.Tensor) -> torch.Tensor:
    u, _, vh = torch.linalg.svd(pose[:3, :3])
    out = pose.clone()
    out[:3, :3] = u @ vh
    return out


def _inside(w2c: torch.Tensor, bounds: tuple[np.ndarray, np.ndarray]) -> bool:
    rot, t = w2c[:3, :3].double().numpy(), w2c[:3, 3].double().numpy()
    centre = -rot.T @ t
    lo, hi = bounds
    return bool(np.all(centre >= lo) and np.all(centre <= hi))


def scene_bounds(centres: np.ndarray, margin: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A box around the mapping cameras, grown by ``margin`` of its size on every side."""
    lo, hi = centres.min(0), centres.max(0)
    pad = margin * np.maximum(hi - lo, 1e-6 + 0.1 * np.linalg.norm(hi - lo))
    return lo - pad, hi + pad


def pick_best(results: list[RefineResult]) -> RefineResult:
    """Of several starts, the one whose last level ended with the lowest loss."""
    finite = [r for r in results if math.isfinite(r.final_loss)]
    return min(finite, key=lambda r: r.final_loss) if finite else results[0]
