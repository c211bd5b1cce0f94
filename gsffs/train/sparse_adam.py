"""Adam for the triplane planes that reads and writes only the texels a step needs.

A joint step reads a small part of the planes (the texels under the kernel taps of the
Gaussians the step's views see), but dense Adam walks every texel of both levels every
step. Adam with a zero gradient is not a no-op (the moments decay and still move the
parameter), so skipping a texel is only exact if its skipped steps are applied before anyone
reads it again. This optimiser keeps, per texel, the last step applied to it and replays the
missing zero-gradient steps (``triplane_kernels.adam_catch_up``) when a step is about to read
the texel, when it is updated, and before the state is saved (:meth:`flush`). For gradients
that are zero outside the updated texels it follows dense ``torch.optim.Adam`` to float32
rounding (the tests check it against ``Adam(fused=True)``).

Use per step: :meth:`prepare` each level with the texels the step will read and those it
will update, run forward and backward with the plane gradients going into :meth:`sink`
(see ``TriplaneField.sample_frames``), then :meth:`step` (or :meth:`discard` for a step that
is not applied). The state saves in the dense optimiser's layout (:meth:`state`), so
checkpoints move freely between this optimiser and ``torch.optim.Adam``.
"""

from __future__ import annotations

import numpy as np
import torch

from gsffs.model import triplane_kernels as kernels


class SparsePlaneAdam:
    """Adam (no weight decay, no amsgrad) on channels-last [3, D, R, R] plane parameters."""

    def __init__(
        self,
        planes: dict[str, torch.nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-15,
    ) -> None:
        self.planes = dict(planes)
        self.hyper = np.array([lr, betas[0], betas[1], eps], dtype=np.float64)
        self.exp_avg: dict[str, torch.Tensor] = {}
        self.exp_avg_sq: dict[str, torch.Tensor] = {}
        self.steps: dict[str, int] = {}
        self._last: dict[str, np.ndarray] = {}
        self._grad: dict[str, np.ndarray] = {}
        self._pending: dict[str, np.ndarray] = {}
        for name, p in self.planes.items():
            if p.dtype != torch.float32 or not p.is_contiguous(memory_format=torch.channels_last):
                raise ValueError(f"plane {name!r} must be float32 and channels-last")
            self.load_state(name, torch.zeros_like(p), torch.zeros_like(p), 0)

    # ---- [T, D] numpy views of one level (T = 3 R R texels) -------------------------------
    def _rows(self, t: torch.Tensor) -> np.ndarray:
        cl = t.detach().permute(0, 2, 3, 1)  # [3, R, R, D], contiguous for channels-last
        return cl.numpy().reshape(-1, t.shape[1])

    def sink(self, name: str) -> np.ndarray:
        """The [3, R, R, D] gradient buffer of a level; zero except where the pending update
        texels are (each step zeroes what it read)."""
        return self._grad[name]

    def prepare(self, name: str, read: np.ndarray, update: np.ndarray) -> None:
        """Before a step's forward: bring the texels it reads (``read`` flat indices) up to
        date, and remember the texels it will update (``update``, flat, within ``read``)."""
        self._catch_up(name, read)
        self._pending[name] = update

    def step(self) -> None:
        """Adam step on the pending texels of each prepared level, with the sink's gradient."""
        for name, texels in self._pending.items():
            self.steps[name] += 1
            kernels.adam_step_subset(
                self._rows(self.planes[name]),
                self._rows(self.exp_avg[name]),
                self._rows(self.exp_avg_sq[name]),
                self._grad[name].reshape(len(self._last[name]), -1),
                self._last[name],
                texels,
                self.steps[name],
                self.hyper,
            )
        self._pending.clear()

    def discard(self) -> None:
        """Drop the prepared step (e.g. a non-finite loss): clear its gradients, no update."""
        for name, texels in self._pending.items():
            self._grad[name].reshape(len(self._last[name]), -1)[texels] = 0.0
        self._pending.clear()

    def flush(self) -> None:
        """Bring every texel up to date (before the planes or the state are read as a whole)."""
        for name in self.planes:
            self._catch_up(name, np.arange(len(self._last[name]), dtype=np.int64))

    def _catch_up(self, name: str, texels: np.ndarray) -> None:
        kernels.adam_catch_up(
            self._rows(self.planes[name]),
            self._rows(self.exp_avg[name]),
            self._rows(self.exp_avg_sq[name]),
            self._last[name],
            texels,
            self.steps[name],
            self.hyper,
        )

    # ---- state, in torch.optim.Adam's layout ------------------------------------------------
    def state(self, name: str) -> tuple[torch.Tensor, torch.Tensor, int]:
        """(exp_avg, exp_avg_sq, step) of a level, up to date (flushes first)."""
        self.flush()
        return self.exp_avg[name], self.exp_avg_sq[name], self.steps[name]

    def load_state(
        self, name: str, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor, step: int
    ) -> None:
        """Set a level's state (dense Adam's moments and step count); every texel is then
        up to date at ``step``."""
        p = self.planes[name]
        # empty_like keeps the parameter's channels-last layout, which the kernels' views need.
        self.exp_avg[name] = torch.empty_like(p).copy_(exp_avg)
        self.exp_avg_sq[name] = torch.empty_like(p).copy_(exp_avg_sq)
        self.steps[name] = int(step)
        n_texels = 3 * p.shape[2] * p.shape[3]
        self._last[name] = np.full(n_texels, int(step), dtype=np.int64)
        self._grad[name] = np.zeros((3, p.shape[2], p.shape[3], p.shape[1]), dtype=np.float32)
        self._pending.pop(name, None)
