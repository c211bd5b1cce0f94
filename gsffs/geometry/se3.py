"""Rigid transforms: se(3) exp/log on 4x4 matrices, inversion, composition.

Twist convention xi = (rho, theta): rho the translational part, theta the rotation vector,
as MonoGS and pixloc use. Pose updates are left multiplications on world-to-camera:
T_w2c <- exp(xi) @ T_w2c.
"""

from __future__ import annotations

import torch

from gsffs.geometry.so3 import _rotation_coefficients, skew, so3_log

_SMALL_ANGLE2 = 1e-6


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """[..., 6] twist (rho, theta) -> [..., 4, 4] rigid transform."""
    rho, theta = xi[..., :3], xi[..., 3:]
    theta2 = (theta * theta).sum(-1)
    a, b, c = _rotation_coefficients(theta2)
    k = skew(theta)
    k2 = k @ k
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(k.shape)
    rot = eye + a[..., None, None] * k + b[..., None, None] * k2
    v = eye + b[..., None, None] * k + c[..., None, None] * k2
    t = (v @ rho[..., None])[..., 0]
    return make_transform(rot, t)


def se3_log(transform: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] rigid transform -> [..., 6] twist (rho, theta)."""
    rot, t = transform[..., :3, :3], transform[..., :3, 3]
    theta = so3_log(rot)
    theta2 = (theta * theta).sum(-1)
    a, b, _ = _rotation_coefficients(theta2)
    small = theta2 < _SMALL_ANGLE2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    # V^-1 = I - K/2 + d K^2 with d = (1 - A / (2B)) / theta^2 -> 1/12 + theta^2/720 at 0.
    d = torch.where(small, 1.0 / 12 + theta2 / 720, (1 - a / (2 * b)) / safe2)
    k = skew(theta)
    eye = torch.eye(3, dtype=transform.dtype, device=transform.device).expand(k.shape)
    v_inv = eye - 0.5 * k + d[..., None, None] * (k @ k)
    rho = (v_inv @ t[..., None])[..., 0]
    return torch.cat([rho, theta], -1)


def make_transform(rot: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation and [..., 3] translation -> [..., 4, 4]."""
    top = torch.cat([rot, t[..., None]], -1)
    bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype, device=rot.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def invert_transform(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of a rigid [..., 4, 4] transform (R^T, -R^T t)."""
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    t = transform[..., :3, 3]
    return make_transform(rot_t, -(rot_t @ t[..., None])[..., 0])


def apply_transform(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a [4, 4] transform to [..., 3] points."""
    return points @ transform[:3, :3].T + transform[:3, 3]
