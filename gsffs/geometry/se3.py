"""Rigid transforms: se(3) exp/log on 4x4 matrices, inversion, composition, pose updates.

Twist convention xi = (rho, theta): rho the translational part, theta the rotation vector,
as MonoGS and pixloc use. Pose updates are left multiplications on world-to-camera:
T_w2c <- exp(xi) @ T_w2c (:func:`left_update`); :func:`orthonormalize` removes the drift
that many composed updates leave in the rotation block.
"""

from __future__ import annotations

import torch

from gsffs.errors import InputError
from gsffs.geometry.so3 import rotation_coefficients, skew, so3_log

_SMALL_ANGLE2 = 1e-6


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """[..., 6] twist (rho, theta) -> [..., 4, 4] rigid transform."""
    rho, theta = xi[..., :3], xi[..., 3:]
    theta2 = (theta * theta).sum(-1)
    a, b, c = rotation_coefficients(theta2)
    k = skew(theta)
    k2 = k @ k
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(k.shape)
    rot = eye + a[..., None, None] * k + b[..., None, None] * k2
    v = eye + b[..., None, None] * k + c[..., None, None] * k2
    t = (v @ rho[..., None])[..., 0]
    return make_transform(rot, t)


def left_update(
    xi: torch.Tensor, w2c: torch.Tensor, scale: float | torch.Tensor = 1.0
) -> torch.Tensor:
    """exp(xi * scale) @ w2c: the world-to-camera pose ``w2c`` [4, 4] moved by the twist
    ``xi`` [6] = (rho, theta), differentiable in both.

    ``scale``: a float multiplies rho only (translation in units of e.g. the scene depth, so
    that one step size fits rotation and translation, docs/method.md §3); a [6] tensor
    multiplies each coordinate.
    """
    if not isinstance(xi, torch.Tensor) or xi.shape != (6,):
        raise InputError(f"xi: expected a [6] tensor (rho, theta), got {getattr(xi, 'shape', xi)}")
    if not isinstance(scale, torch.Tensor):
        scale = xi.new_tensor([float(scale)] * 3 + [1.0] * 3)
    return se3_exp(xi * scale) @ w2c


def orthonormalize(transform: torch.Tensor) -> torch.Tensor:
    """A copy of the rigid [..., 4, 4] ``transform`` whose rotation block is replaced by the
    nearest orthonormal matrix U V^T (SVD): against the drift of many composed updates."""
    u, _, vh = torch.linalg.svd(transform[..., :3, :3])
    out = transform.clone()
    out[..., :3, :3] = u @ vh
    return out


def se3_log(transform: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] rigid transform -> [..., 6] twist (rho, theta)."""
    rot, t = transform[..., :3, :3], transform[..., :3, 3]
    theta = so3_log(rot)
    theta2 = (theta * theta).sum(-1)
    a, b, _ = rotation_coefficients(theta2)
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
