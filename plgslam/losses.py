"""Every loss term of PLGSLAM: rendering and SDF losses (Sec. 3.5, with ESLAM's centre/tail
split), the smoothness prior, and the bundle-adjustment terms between keyframe pairs (neural
warping, eq. 6; SIFT reprojection, eq. 7).

The rendering terms take the rays' samples (:func:`plgslam.render.query_samples`) and their
observations; their formulas are those of :mod:`plgslam.kernels.reference.render_loss`.
"""
from __future__ import annotations

import functools

import torch

from . import ops
from .config import LossConfig
from .geometry import project


@functools.lru_cache(maxsize=32)
def loss_weights(cfg: LossConfig, use_sdf: bool, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(5,) the weights of :data:`plgslam.ops.RENDER_LOSS_TERMS` on ``device`` (the SDF terms' 0
    without ``use_sdf``); cached, so a captured CUDA graph copies nothing from the host."""
    sdf = (cfg.free_space, cfg.sdf_center, cfg.sdf_tail) if use_sdf else (0.0, 0.0, 0.0)
    return torch.tensor([cfg.color, cfg.depth, *sdf], dtype=dtype, device=device)


def rendering_loss(sdf, rgb, z, beta, color, depth, mask, cfg: LossConfig, truncation: float,
                   use_sdf: bool = True, backend: str = "auto"):
    """Composite rays from their samples (sdf (R, K), rgb (R, K, 3) at depths z (R, K)) and weigh
    their colour, depth and (optionally) SDF terms against the observations color (R, 3) and
    depth (R,) over the rays of ``mask`` (R,) (one fused op). Returns (loss (), dict of the
    rendered depth (R,) and color (R, 3), differentiable, and the unweighted terms (5,))."""
    w = loss_weights(cfg, use_sdf, sdf.device, sdf.dtype)
    loss, parts, d, c = ops.render_loss(sdf, rgb, z, beta, color, depth, mask, truncation, w, backend=backend)
    return loss, {"depth": d, "color": c, "parts": parts}


def smoothness(field, cfg: LossConfig, generator: torch.Generator) -> torch.Tensor:
    """Smoothness loss over a random region of every geometry plane of ``field``."""
    geo_planes = range(3 * field.n_geo)
    regions = ops.random_regions(field.layout, cfg.smooth_region, generator=generator, planes=geo_planes)
    return ops.smoothness_loss(field.features, field.layout, regions, backend=field.backend)


# ---- terms of the bundle adjustment between keyframe pairs -------------------------------------

def bilinear(img: torch.Tensor, uv: torch.Tensor, slot: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear samples of (H, W, C) ``img``, or of (S, H, W, C) images at ``slot`` (M,), at
    (M, 2) pixel coordinates (clamped to the image, NaN read as 0) -> (M, C); differentiable
    w.r.t. uv."""
    imgs = img[None] if slot is None else img
    s, h, w, c = imgs.shape
    slot = torch.zeros(len(uv), dtype=torch.long, device=uv.device) if slot is None else slot
    uv = torch.nan_to_num(uv)                 # a NaN coordinate must not become a wild index
    x, y = uv[:, 0].clamp(0, w - 1), uv[:, 1].clamp(0, h - 1)
    x0 = x.detach().floor().clamp(max=max(w - 2, 0)).long()
    y0 = y.detach().floor().clamp(max=max(h - 2, 0)).long()
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    flat = imgs.reshape(-1, c)
    i00 = (slot * h + y0) * w + x0
    dx, dy = int(w > 1), int(h > 1) * w
    top = flat[i00] * (1 - fx) + flat[i00 + dx] * fx
    bottom = flat[i00 + dy] * (1 - fx) + flat[i00 + dy + dx] * fx
    return top * (1 - fy) + bottom * fy


def warping_loss(r, o, d, which, partner, poses, images, K):
    """Neural warping losses (PLGSLAM eq. 6): the surface point rendered along a ray of
    frame ``which`` is moved by the relative pose into frame ``partner[which]``, where its
    rendered colour and its depth must match that frame's observation.

    Args: r: render dict; o, d: (R, 3) rays; which: (R,) frame slot of each ray;
        partner: (S,) long, the slot each slot warps into (-1: none); poses: (S, 4, 4);
        images: (rgb (S, H, W, 3), depth (S, H, W)) or a list of S (rgb, depth) pairs.
    Returns: (colour loss, depth loss) scalars, means over the rays that land inside their
    partner frame (no host-device synchronisation)."""
    rgb_t, dep_t = images if isinstance(images, tuple) else (torch.stack([i[0] for i in images]),
                                                             torch.stack([i[1] for i in images]))
    tgt = partner[which]
    slot = tgt.clamp_min(0)
    x = o + r["depth"][:, None] * d
    uv, z = project(K, poses[slot], x)
    h, w = dep_t.shape[1:]
    inside = (tgt >= 0) & (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    col = bilinear(rgb_t, uv, slot)
    dep = bilinear(dep_t[..., None], uv, slot)[:, 0]
    gap = (dep - z).abs()
    c_err = (r["color"] - col).abs().sum(-1)
    d_err = torch.where((dep > 0) & (gap < 0.2), gap, torch.zeros_like(gap))
    m = inside.to(c_err.dtype)
    count = m.sum().clamp_min(1)
    return (c_err * m).sum() / count, (d_err * m).sum() / count


def pack_matches(matches: dict | None, slot_of: dict, device):
    """The SIFT matches of every keyframe pair (a, b) with both in ``slot_of`` (keyframe id ->
    pose slot), concatenated on ``device``: (slot_a (M,), slot_b (M,), P_a (M, 3) points in
    camera a, uv_b (M, 2) pixels in b), or None when there are none."""
    parts = [(slot_of[a], slot_of[b], m[0], m[1]) for (a, b), m in (matches or {}).items()
             if m is not None and a in slot_of and b in slot_of and len(m[0])]
    if not parts:
        return None
    sa = torch.cat([torch.full((len(p),), a, dtype=torch.long) for a, _, p, _ in parts])
    sb = torch.cat([torch.full((len(p),), b, dtype=torch.long) for _, b, p, _ in parts])
    P = torch.cat([torch.as_tensor(p, dtype=torch.float32) for _, _, p, _ in parts])
    uv = torch.cat([torch.as_tensor(q, dtype=torch.float32) for _, _, _, q in parts])
    return ops.upload(sa, torch.long, device), ops.upload(sb, torch.long, device), \
        ops.upload(P, torch.float32, device), ops.upload(uv, torch.float32, device)


def packed_reprojection_loss(packed, poses: torch.Tensor, K: torch.Tensor, weight: torch.Tensor | None = None):
    """Huber(3 px) reprojection error of :func:`pack_matches` output under ``poses`` (S, 4, 4):
    the mean over the matches, or their ``weight`` (M,) weighted mean (0 for padding)."""
    sa, sb, P_a, uv_b = packed
    Ta = poses[sa]
    x_w = (Ta[:, :3, :3] @ P_a[..., None])[..., 0] + Ta[:, :3, 3]
    uv, _ = project(K, poses[sb], x_w)
    err = torch.nn.functional.huber_loss(uv, uv_b, delta=3.0, reduction="none").sum(-1)
    return err.mean() if weight is None else (err * weight).sum() / weight.sum().clamp_min(1)


def reprojection_loss(matches: dict, slot_of: dict, poses: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """SIFT reprojection error (PLGSLAM eq. 7), Huber(3 px), mean over the matches of every
    keyframe pair (a, b) with both a and b in ``slot_of`` (keyframe id -> pose slot)."""
    packed = pack_matches(matches, slot_of, poses.device)
    return poses.sum() * 0 if packed is None else packed_reprojection_loss(packed, poses, K)
