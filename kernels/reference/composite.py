"""SDF-to-density volume compositing (PLGSLAM eq. 4-5), pure torch.

.. math::
    \\sigma_k = \\frac{1}{\\beta} \\mathrm{sigmoid}(-s_k / \\beta), \\quad
    w_k = \\exp\\Big(-\\sum_{m<k} \\sigma_m\\Big) (1 - e^{-\\sigma_k}), \\quad
    \\hat d = \\sum_k w_k z_k, \\quad \\hat c = \\sum_k w_k c_k

``s`` is the SDF in units of the truncation distance, as in the paper.
"""
from __future__ import annotations

import torch


def composite(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, beta: torch.Tensor):
    """Render depth and colour along rays.

    Args:
        sdf: (R, K) SDF at the samples.
        rgb: (R, K, 3) colour at the samples.
        z: (R, K) sample depths (no gradient flows to z).
        beta: () positive sharpness.
    Returns:
        depth (R,), color (R, 3), weights (R, K).
    """
    sigma = torch.sigmoid(-sdf / beta) / beta
    acc = torch.cumsum(sigma, dim=-1)
    trans = torch.exp(-(acc - sigma))          # exp(-sum_{m<k} sigma_m)
    weights = trans * (1 - torch.exp(-sigma))
    depth = (weights * z.detach()).sum(-1)
    color = (weights[..., None] * rgb).sum(-2)
    return depth, color, weights


def composite_cumprod(sdf, rgb, z, beta):
    """The ESLAM-style baseline: alpha, then transmittance by ``cumprod``."""
    alpha = 1 - torch.exp(-torch.sigmoid(-sdf / beta) / beta)
    ones = torch.ones_like(alpha[:, :1])
    trans = torch.cumprod(torch.cat([ones, 1 - alpha + 1e-10], -1), -1)[:, :-1]
    weights = alpha * trans
    return (weights * z).sum(-1), (weights[..., None] * rgb).sum(-2), weights
