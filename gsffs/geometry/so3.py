"""Rotations: quaternions (w first), so(3) exp/log, validity checks.

Everything is batched over leading dimensions and differentiable. Small-angle branches use
Taylor series selected with ``torch.where`` on a *safe* argument, so that gradients stay
finite at exactly zero rotation (the unused branch never sees a 0/0).
"""

from __future__ import annotations

import torch

# Below this squared angle the Taylor expansions are used (error < 1e-12 in float64).
_SMALL_ANGLE2 = 1e-6


def skew(w: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrix, so that skew(w) @ v == w x v."""
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -wz, wy], -1),
            torch.stack([wz, zero, -wx], -1),
            torch.stack([-wy, wx, zero], -1),
        ],
        -2,
    )


def rotation_coefficients(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, stable at t = 0."""
    small = theta2 < _SMALL_ANGLE2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = safe2.sqrt()
    a_big, b_big = torch.sin(t) / t, (1 - torch.cos(t)) / safe2
    c_big = (t - torch.sin(t)) / (safe2 * t)
    a_small = 1 - theta2 / 6 + theta2**2 / 120
    b_small = 0.5 - theta2 / 24 + theta2**2 / 720
    c_small = 1.0 / 6 - theta2 / 120 + theta2**2 / 5040
    return (
        torch.where(small, a_small, a_big),
        torch.where(small, b_small, b_big),
        torch.where(small, c_small, c_big),
    )


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: [..., 3] axis-angle -> [..., 3, 3] rotation matrix."""
    theta2 = (w * w).sum(-1)
    a, b, _ = rotation_coefficients(theta2)
    k = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] quaternion (w, x, y, z), normalised here -> [..., 3, 3] rotation."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 4] unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: of the four candidate formulas the one with the largest pivot is used,
    so the result is accurate for every rotation, including 180 degrees.
    """
    m = r
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    pivots = torch.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    choice = pivots.argmax(-1)
    cands = []
    # Each candidate is 4 * q_k * q (k the pivot component); normalising removes the factor.
    cands.append(
        torch.stack(
            [
                1 + tr,
                m[..., 2, 1] - m[..., 1, 2],
                m[..., 0, 2] - m[..., 2, 0],
                m[..., 1, 0] - m[..., 0, 1],
            ],
            -1,
        )
    )
    cands.append(
        torch.stack(
            [
                m[..., 2, 1] - m[..., 1, 2],
                1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                m[..., 0, 1] + m[..., 1, 0],
                m[..., 0, 2] + m[..., 2, 0],
            ],
            -1,
        )
    )
    cands.append(
        torch.stack(
            [
                m[..., 0, 2] - m[..., 2, 0],
                m[..., 0, 1] + m[..., 1, 0],
                1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                m[..., 1, 2] + m[..., 2, 1],
            ],
            -1,
        )
    )
    cands.append(
        torch.stack(
            [
                m[..., 1, 0] - m[..., 0, 1],
                m[..., 0, 2] + m[..., 2, 0],
                m[..., 1, 2] + m[..., 2, 1],
                1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
            ],
            -1,
        )
    )
    stacked = torch.stack(cands, -2)  # [..., 4 candidates, 4]
    q = torch.gather(stacked, -2, choice[..., None, None].expand(*choice.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def so3_log(r: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 3] axis-angle with angle in [0, pi]."""
    q = matrix_to_quat(r)
    w, v = q[..., 0], q[..., 1:]
    s2 = (v * v).sum(-1)
    small = s2 < _SMALL_ANGLE2
    s = torch.where(small, torch.ones_like(s2), s2).sqrt()
    # angle = 2 atan2(s, w); factor = angle / s, with its series 2/w - 2 s^2 / (3 w^3) near 0.
    factor_big = 2 * torch.atan2(s, w) / s
    factor_small = 2 / w - 2 * s2 / (3 * w**3)
    return torch.where(small, factor_small, factor_big)[..., None] * v
