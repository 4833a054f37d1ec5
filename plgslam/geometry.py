"""Rigid-body helpers: SE(3) exponential (minimal 6-vector pose updates) and pose algebra."""
from __future__ import annotations

import torch


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    o = torch.zeros_like(w[..., 0])
    return torch.stack([o, -w[..., 2], w[..., 1], w[..., 2], o, -w[..., 0], -w[..., 1], w[..., 0], o],
                       -1).view(*w.shape[:-1], 3, 3)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation (Rodrigues; exact at w = 0)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]
    theta = torch.sqrt(theta2 + 1e-24)
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / (theta2 + 1e-24))
    k = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (...) its angle (rad)."""
    cos = (torch.diagonal(R, dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.acos(cos.clamp(-1.0, 1.0))


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """(3, 3) rotation of angle below pi -> (3,) axis-angle (the inverse of :func:`so3_exp`)."""
    angle = rotation_angle(R)
    v = torch.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v * (0.5 if float(angle) < 1e-6 else float(angle / (2 * torch.sin(angle))))


def apply_delta(T: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Pose (..., 4, 4) updated by a 6-vector [rotation (3), translation (3)]:
    R' = R exp(w), t' = t + v (rotation about the camera centre)."""
    out = T.clone()
    out[..., :3, :3] = T[..., :3, :3] @ so3_exp(delta[..., :3])
    out[..., :3, 3] = T[..., :3, 3] + delta[..., 3:]
    return out


def invert(T: torch.Tensor) -> torch.Tensor:
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1
    return out


def transform(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply (4, 4) or (N, 4, 4) poses to (N, 3) points."""
    return (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]


def orthonormalize(T: torch.Tensor) -> torch.Tensor:
    """The nearest proper rotation (SVD) in place of the rotation block of (..., 4, 4) poses,
    so that composing poses cannot accumulate round-off into a non-rigid matrix."""
    U, _, Vh = torch.linalg.svd(T[..., :3, :3].double())
    d = torch.det(U @ Vh)
    U = torch.cat([U[..., :, :2], U[..., :, 2:] * d[..., None, None]], -1)
    out = T.clone()
    out[..., :3, :3] = (U @ Vh).to(T.dtype)
    return out


def project(K: torch.Tensor, T_wc: torch.Tensor, x_w: torch.Tensor):
    """World points (M, 3) into cameras T_wc (M, 4, 4) or (4, 4): (uv (M, 2), z (M,))."""
    R, t = T_wc[..., :3, :3], T_wc[..., :3, 3]
    pc = (R.transpose(-1, -2) @ (x_w - t)[..., None])[..., 0]
    z = pc[:, 2]
    uv = torch.stack([K[0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K[0, 2],
                      K[1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K[1, 2]], -1)
    return uv, z
