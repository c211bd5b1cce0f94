"""Pose refinement on SE(3) through the differentiable rasterizer (paper sec. 3.3 / 4).

The pose is a world-to-camera T updated by left multiplication, T <- exp(xi) T with
xi = (rho, theta) (docs/method.md §4, MonoGS / pixloc): ``geometry.se3.left_update``, the one
update that the optimisers here and :class:`PoseParameter` (a pose as an ``nn.Module``, for
hand-written optimisation loops) share. The objective is a callable of the pose: this module
never calls the renderer itself. Levels run in order (coarse, then fine),
each with its own objective, step count and learning rate. Two optimisers: Adam as in the
paper (xi folded into T and reset to zero after every step), and L-BFGS with a line search
(xi relative to the level's start), the cpu profile's choice: it needs ~2.6x fewer renders.

Step size. The paper's learning rates (coarse/fine 0.2/0.1 on 7-Scenes, 0.5/0.2 on
Cambridge) cannot be plain Adam rates on radians (0.2 rad = 11 degrees per step). We optimise
a scaled twist xi = STEP_UNIT * (p_rho * scene_distance, p_theta): one unit of the parameter
is 0.01 rad of rotation and 1% of the median camera-to-scene distance of translation, so one
learning rate fits both (docs/method.md §3: translation gradients are 10-50x smaller than
rotation ones otherwise) and the paper's values mean ~0.1 degree steps.

Robustness: a NaN loss or a camera leaving the scene's bounds ends the level ("diverged"),
and so does a loss that has not improved on its best for ``patience`` evaluations
("stalled"); the best pose seen is kept and returned with a per-query status. A start that
lies outside the bounds grows them around itself (it is refined, not stopped where it is).

Did it converge? A loss that falls little says nothing by itself (a start already at the
optimum does not fall either), so the last level's objective is probed around the estimate
(:func:`probe_minimum`): one step of ``PROBE_STEP`` units (1.15 deg, 2 % of the scene
distance) both ways along each of the six twist axes, forward renders only. If a probe is
lower than the estimate, the refinement stopped on a slope ("not_converged: not a minimum");
if along some axis the loss curves up by less than ``FLAT_RISE`` of itself (the mean of the
two probes' rises: a curvature, so that an estimate a little to one side of a sharp minimum,
one probe barely above it and the other far, is not taken for a flat one), the objective
does not determine the pose there ("not_converged: flat"), e.g. label maps that do not
change over the object. A last level that stalled is probed too: stalling at a determined minimum
is convergence ("ok"). The result's ``confidence`` is the last level's agreement at the
estimate (the share of the query's label pixels the render repeats, or the feature cosine
averaged over the query with 0 where nothing is rendered); below ``min_confidence`` the
status is "not_converged: low confidence": a probe alone passes a pose that sees a sliver
of the scene whose few pixels agree (a local minimum of a mean over covered pixels).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from gsffs.geometry.conventions import camera_center
from gsffs.geometry.se3 import left_update, orthonormalize

STEP_UNIT = 0.01
OPTIMIZERS = ("adam", "lbfgs")

# objective(w2c [4,4] tensor, differentiable) -> scalar loss tensor
Objective = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class Level:
    name: str
    objective: Objective
    steps: int  # Adam: steps; L-BFGS: iterations (at most 1.25x as many evaluations)
    lr: float
    # agreement(w2c) -> [0, 1]: how well the render at w2c explains the query (an inlier
    # ratio); the last level's, at the estimate, is the result's confidence
    agreement: Callable[[torch.Tensor], float] | None = None
    # L-BFGS: the level ends, converged ("ok"), once two improving iterations in a row each
    # moved the twist by at most this (twist units); 0: every iteration runs
    step_tolerance: float = 0.0


@dataclass
class Probe:
    """The last level's loss around the estimate (:func:`probe_minimum`)."""

    loss: float  # at the estimate
    # per twist axis (rho x, y, z, theta x, y, z): the lower of the two probes' losses minus
    # the estimate's, relative to |loss|
    rises: list[float]
    evaluations: int
    # per twist axis: the mean of the two probes' rises (one probe's where the other saw
    # nothing), relative to |loss|: how much the loss curves up there
    curvatures: list[float] = field(default_factory=list)

    @property
    def minimum(self) -> bool:
        """No probe lower than the estimate (beyond float32 noise)."""
        return min(self.rises) > -MIN_TOLERANCE

    @property
    def sharpness(self) -> float:
        """The curvature along the least determined axis (relative to the loss)."""
        return min(self.curvatures or self.rises)

    def status(self) -> str:
        if not self.minimum:
            return "not_converged: not a minimum"
        if self.sharpness < FLAT_RISE:
            return "not_converged: flat"
        return "ok"

    def as_dict(self) -> dict:
        return {
            "loss": self.loss,
            "rises": self.rises,
            "curvatures": self.curvatures,
            "sharpness": self.sharpness,
            "minimum": self.minimum,
            "evaluations": self.evaluations,
        }


# probe step in twist units (STEP_UNIT): 0.02 rad = 1.15 deg, 2 % of the scene distance
PROBE_STEP = 2.0
# a probe lower than the estimate by more than this (relative) means: not a minimum
MIN_TOLERANCE = 1e-4
# an axis along which the loss rises by less than this (relative) is undetermined
FLAT_RISE = 1e-3


@dataclass
class RefineResult:
    w2c: np.ndarray  # best pose seen, world-to-camera
    # "ok", "diverged: ...", "stalled" (of the last level run; "stalled" only where the probe
    # was off), "not_converged: ..." (the probe)
    status: str
    initial_loss: float
    final_loss: float
    levels: list[dict] = field(default_factory=list)  # per level: steps, ms_per_step, losses
    probe: Probe | None = None
    confidence: float | None = None  # the last level's agreement at w2c


class PoseParameter(nn.Module):
    """A world-to-camera pose refined by a twist: ``matrix()`` = exp(xi) @ base.

    ``translation_scale`` multiplies rho (e.g. the scene depth), so that one learning rate
    fits rotation and translation (docs/method.md §3). After each optimiser step call
    ``commit()``: it folds xi into ``base`` and zeros xi (MonoGS / pixloc convention), so xi
    always stays small.
    """

    def __init__(self, viewmat: torch.Tensor, translation_scale: float = 1.0):
        super().__init__()
        self.register_buffer("base", viewmat.detach().clone())
        self.xi = nn.Parameter(torch.zeros(6, dtype=viewmat.dtype, device=viewmat.device))
        self.translation_scale = float(translation_scale)

    def matrix(self) -> torch.Tensor:
        """Current pose exp(xi) @ base (differentiable in xi)."""
        return left_update(self.xi, self.base, self.translation_scale)

    forward = matrix

    @torch.no_grad()
    def commit(self) -> None:
        """base <- exp(xi) @ base, xi <- 0; re-orthonormalise the rotation against drift."""
        self.base.copy_(orthonormalize(self.matrix()))
        self.xi.zero_()


class _Stop(Exception):
    """Ends a level early; the message is the level's status."""


class _Converged(Exception):
    """Ends a level early that met its convergence test (status "ok")."""


class _Tracker:
    """Every objective evaluation of a level: best pose, patience, bounds, progress."""

    def __init__(self, level: Level, bounds, patience: int, on_step) -> None:
        self.level, self.bounds, self.patience, self.on_step = level, bounds, patience, on_step
        self.best_loss, self.best_pose = math.inf, None
        self.first_loss = math.nan
        self.evaluations, self.since_best = 0, 0

    def outside(self, pose: torch.Tensor) -> bool:
        return self.bounds is not None and not _inside(pose.detach(), self.bounds)

    def evaluate(self, pose: torch.Tensor) -> torch.Tensor:
        """The level's loss at ``pose`` (inside the bounds); raises _Stop on a NaN or a stall."""
        loss = self.level.objective(pose)
        value = float(loss.detach())
        self.evaluations += 1
        if not math.isfinite(value):
            raise _Stop("diverged: non-finite loss")
        if self.evaluations == 1:
            self.first_loss = value
        if self.on_step is not None:
            self.on_step(self.level.name, self.evaluations, value)
        if value < self.best_loss:
            self.best_loss, self.best_pose, self.since_best = value, pose.detach().clone(), 0
        else:
            self.since_best += 1
            if self.since_best >= self.patience:
                raise _Stop("stalled")
        return loss


LEFT_BOUNDS = "diverged: camera left the scene bounds"


def _run_adam(track: _Tracker, base: torch.Tensor, scale: torch.Tensor) -> None:
    """Adam on the twist, folded into the pose after every step (so xi stays small)."""
    param = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([param], lr=track.level.lr)
    for _ in range(track.level.steps):
        pose = left_update(param, base, scale)
        if track.outside(pose):
            raise _Stop(LEFT_BOUNDS)
        loss = track.evaluate(pose)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            base = orthonormalize(left_update(param, base, scale))
            param.zero_()


# L-BFGS: trial points of the line search outside the bounds are answered with a penalty
# (the search backs off); this many in one level end it as diverged.
MAX_OUTSIDE_TRIALS = 5


def _run_lbfgs(track: _Tracker, base: torch.Tensor, scale: torch.Tensor) -> None:
    """L-BFGS with a strong-Wolfe line search on the twist around the level's start.

    A deviation from the paper (Adam) for the CPU: on six fox queries it reached the same
    median translation error and a rotation error within 10 % of Adam's 140 steps in 54
    evaluations, 2.8x faster (benchmarks/results/refinement_feature.md). Adam's steps have a
    fixed size per coordinate, so from a retrieval start it travels slowly and then
    oscillates. Six parameters, so the quasi-Newton model is cheap; xi is relative to the
    level's start.
    The loss is divided by the L1 norm of its first gradient, so that the first step (torch
    takes lr / |g|_1 along -g) is ``lr`` units: 0.01 rad / 1% of the scene distance at lr 1.
    The level's ``step_tolerance`` (twist units): it ends, converged, once two improving
    iterations in a row each moved no coordinate of the twist by more than this (torch's own
    tests are off: its loss-change test stopped fox queries in a flat valley, farther from
    the truth).
    """
    step_tolerance = track.level.step_tolerance
    param = torch.zeros(6, requires_grad=True)
    steps = track.level.steps
    opt = torch.optim.LBFGS(
        [param],
        lr=track.level.lr,
        max_iter=steps,
        max_eval=steps * 5 // 4,
        history_size=10,
        tolerance_grad=1e-9,
        tolerance_change=1e-9,
        line_search_fn="strong_wolfe",
    )
    norm: list[float] = []  # 1 / |g0|_1, fixed at the first evaluation
    outside = 0
    # The convergence test compares iterates: the best twist seen when L-BFGS starts an
    # iteration (its line search only accepts a lower loss, so that is the last iterate);
    # consecutive evaluations are no measure, the line search's trials can lie close.
    best = {"x": None}  # the twist of the tracker's best pose
    iterate = {"n": 0, "x": None, "small": 0}

    def converged() -> bool:
        n = opt.state[param].get("n_iter", 0)
        if n == iterate["n"]:
            return False
        iterate["n"] = n
        x = best["x"]
        # An iteration that found no lower loss moved nothing: it neither counts nor resets
        # (the patience test handles a level that stops improving).
        if iterate["x"] is not None and x is not None and x is not iterate["x"]:
            moved = float((x - iterate["x"]).abs().max())
            iterate["small"] = iterate["small"] + 1 if moved <= step_tolerance else 0
        iterate["x"] = x
        return iterate["small"] >= 2

    def closure() -> torch.Tensor:
        nonlocal outside
        if step_tolerance > 0 and converged():
            raise _Converged()
        opt.zero_grad(set_to_none=True)
        pose = left_update(param, base, scale)
        if track.outside(pose):
            outside += 1
            if outside >= MAX_OUTSIDE_TRIALS:
                raise _Stop(LEFT_BOUNDS)
            penalty = 10.0 * (abs(track.best_loss) + 1.0) * (norm[0] if norm else 1.0)
            return (param * 0.0).sum() + penalty
        loss = track.evaluate(pose)
        if track.since_best == 0:  # the tracker just took this pose as its best
            best["x"] = param.detach().clone()
        loss.backward()
        if not norm:
            g1 = float(param.grad.abs().sum())
            norm.append(1.0 / g1 if math.isfinite(g1) and g1 > 0 else 1.0)
        param.grad.mul_(norm[0])
        return loss.detach() * norm[0]

    opt.step(closure)


def refine_pose(
    w2c_init: np.ndarray,
    levels: list[Level],
    scene_distance: float,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    patience: int = 40,
    on_step: Callable[[str, int, float], None] | None = None,
    optimizer: str = "adam",
    probe: bool = True,
    min_confidence: float = 0.0,
) -> RefineResult:
    """Refine ``w2c_init`` level by level with ``optimizer`` ("adam" or "lbfgs").

    ``on_step(level name, evaluation, loss)`` is called after every objective evaluation
    (progress display). ``probe``: test the estimate with :func:`probe_minimum` (a last
    level that ended "ok" may become "not_converged: ..."), and so does a result whose
    confidence (the last level's agreement) is below ``min_confidence``. See the module
    docstring for the parametrisation and the statuses.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    run = _run_adam if optimizer == "adam" else _run_lbfgs
    base = torch.as_tensor(np.asarray(w2c_init), dtype=torch.float32).clone()
    if bounds is not None and not _inside(base, bounds):
        # The bounds catch a run that wanders off; a start given outside them (an external
        # initial pose, a perturbed one) must still be refined, not stopped where it stands.
        bounds = _grown_to(bounds, base, START_MARGIN * scene_distance)
    scale = torch.tensor([scene_distance] * 3 + [1.0] * 3) * STEP_UNIT
    best_pose = base.clone()
    initial_loss = math.nan
    status = "ok"
    records = []
    early = False  # the last level ended on its convergence test
    for level in levels:
        status, track, early, record = _run_level(
            run, level, base, scale, bounds, patience, on_step
        )
        if math.isnan(initial_loss):
            initial_loss = track.first_loss
        if track.best_pose is not None:
            best_pose = orthonormalize(track.best_pose)
        records.append(record)
        # The next level starts from the best pose of this one (the level's objective chose it).
        base = best_pose.clone()
    final = records[-1]["best_loss"] if records else math.nan
    probed = None
    # A level that stalled (no better loss for ``patience`` evaluations) may have stalled at
    # the minimum, which is convergence: the probe decides for both.
    if probe and levels and status in ("ok", "stalled"):
        probed = probe_minimum(levels[-1].objective, best_pose, scale)
        status = probed.status()
        left = levels[-1].steps - records[-1]["steps"]
        if early and not probed.minimum and left > 0:
            # The convergence test fired off a minimum (small steps on a slope): the probe
            # overrules it, and the level goes on without the test for the rest of its budget
            # (one record: its steps and time include both parts).
            rest = dataclasses.replace(levels[-1], steps=left, step_tolerance=0.0)
            status, track, _, more = _run_level(
                run, rest, best_pose.clone(), scale, bounds, patience, on_step
            )
            if track.best_pose is not None and track.best_loss < final:
                best_pose, final = orthonormalize(track.best_pose), track.best_loss
            record = records[-1]
            spent = record["ms_per_step"] * record["steps"] + more["ms_per_step"] * more["steps"]
            record["steps"] += more["steps"]
            record["ms_per_step"] = spent / max(record["steps"], 1)
            record.update(best_loss=final, status=status, resumed=True)
            if status in ("ok", "stalled"):
                probed = probe_minimum(levels[-1].objective, best_pose, scale)
                status = probed.status()
    agreement = levels[-1].agreement if levels else None
    confidence = agreement(best_pose) if agreement is not None else None
    if status == "ok" and confidence is not None and confidence < min_confidence:
        status = "not_converged: low confidence"
    return RefineResult(
        best_pose.double().numpy(), status, initial_loss, final, records, probed, confidence
    )


def _run_level(run, level: Level, base, scale, bounds, patience, on_step):
    """One level from ``base``: (status, its tracker, whether the convergence test ended it,
    its record)."""
    track = _Tracker(level, bounds, patience, on_step)
    status, early = "ok", False
    t0 = time.perf_counter()
    try:
        run(track, base, scale)
    except _Stop as stop:
        status = str(stop)
    except _Converged:
        early = True
    elapsed = time.perf_counter() - t0
    record = {
        "level": level.name,
        "steps": track.evaluations,
        "ms_per_step": 1000 * elapsed / max(track.evaluations, 1),
        "first_loss": track.first_loss,
        "best_loss": track.best_loss,
        "status": status,
    }
    return status, track, early, record


def probe_minimum(
    objective: Objective, w2c: torch.Tensor, scale: torch.Tensor, step: float = PROBE_STEP
) -> Probe:
    """``objective`` at ``w2c`` and at ``step`` twist units both ways along each axis
    (``scale``: twist units to rho / theta, as in :func:`refine_pose`); 13 forward
    evaluations."""
    base = torch.as_tensor(w2c, dtype=torch.float32)
    with torch.no_grad():
        loss = float(objective(base))
        rises, curvatures = [], []
        for axis in range(6):
            values = []
            for sign in (1.0, -1.0):
                xi = torch.zeros(6)
                xi[axis] = sign * step
                value = float(objective(left_update(xi, base, scale)))
                if math.isfinite(value):  # e.g. a probe that sees no valid pixel
                    values.append(value)
            norm = max(abs(loss), 1e-12)
            rises.append((min(values, default=math.inf) - loss) / norm)
            curvatures.append((sum(values) / len(values) - loss) / norm if values else math.inf)
    return Probe(loss, rises, 13, curvatures)


def _inside(w2c: torch.Tensor, bounds: tuple[np.ndarray, np.ndarray]) -> bool:
    center = camera_center(w2c.detach().double().numpy())
    lo, hi = bounds
    return bool(np.all(center >= lo) and np.all(center <= hi))


# A start outside the bounds grows them to a box this many scene distances around it.
START_MARGIN = 0.25


def _grown_to(
    bounds: tuple[np.ndarray, np.ndarray], w2c: torch.Tensor, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    center = camera_center(w2c.detach().double().numpy())
    return np.minimum(bounds[0], center - margin), np.maximum(bounds[1], center + margin)


def scene_bounds(centers: np.ndarray, margin: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A box around the mapping cameras, grown by ``margin`` of its size on every side."""
    lo, hi = centers.min(0), centers.max(0)
    pad = margin * np.maximum(hi - lo, 1e-6 + 0.1 * np.linalg.norm(hi - lo))
    return lo - pad, hi + pad


def pick_best(results: list[RefineResult]) -> RefineResult:
    """Of several starts, the one whose last level ended with the lowest loss."""
    finite = [r for r in results if math.isfinite(r.final_loss)]
    return min(finite, key=lambda r: r.final_loss) if finite else results[0]
