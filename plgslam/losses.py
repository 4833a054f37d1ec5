"""Rendering and SDF losses of PLGSLAM (Sec. 3.5), with ESLAM's centre/tail split.

All take the dict of :func:`plgslam.render.render_rays` and the observations of the rays.
"""
from __future__ import annotations

import torch

from . import ops
from .config import LossConfig


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1)


def color_loss(r, color, mask):
    return _masked_mean((r["color"] - color).pow(2).sum(-1), mask)


def depth_loss(r, depth, mask):
    return _masked_mean((r["depth"] - depth).pow(2), mask & (depth > 0))


def sdf_losses(r, depth, mask, truncation: float):
    """(free-space, centre, tail) losses of the samples of rays with a valid depth.

    Samples in front of the surface beyond the truncation band (z < D - tr) are pushed to
    sdf = 1; inside the band the SDF must equal (D - z) / tr, with samples within 0.4 tr
    (centre) and the rest (tail) weighted apart. Samples behind the band are not supervised."""
    z, sdf = r["z"], r["sdf"]
    D = depth[:, None]
    ok = (mask & (depth > 0))[:, None]
    front = ok & (z < D - truncation)
    band = ok & ((z - D).abs() <= truncation)
    centre = band & ((z - D).abs() <= 0.4 * truncation)
    tail = band & ~centre
    err = (sdf * truncation - (D - z)).pow(2)
    return _masked_mean((sdf - 1).pow(2), front), _masked_mean(err, centre), _masked_mean(err, tail)


def rendering_loss(r, color, depth, mask, cfg: LossConfig, truncation: float, use_sdf: bool = True):
    """Weighted sum of colour, depth and (optionally) SDF losses; returns (total, parts dict)."""
    parts = {"color": color_loss(r, color, mask), "depth": depth_loss(r, depth, mask)}
    total = cfg.color * parts["color"] + cfg.depth * parts["depth"]
    if use_sdf:
        fs, centre, tail = sdf_losses(r, depth, mask, truncation)
        parts.update(free_space=fs, sdf_center=centre, sdf_tail=tail)
        total = total + cfg.free_space * fs + cfg.sdf_center * centre + cfg.sdf_tail * tail
    return total, parts


def smoothness(field, cfg: LossConfig, generator: torch.Generator) -> torch.Tensor:
    """Smoothness loss over a random region of every geometry plane of ``field``."""
    geo_planes = range(3 * field.n_geo)
    regions = ops.random_regions(field.layout, cfg.smooth_region, generator=generator, planes=geo_planes)
    return ops.smoothness_loss(field.features, field.layout, regions, backend=field.backend)
