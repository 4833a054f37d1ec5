"""Sample depths along rays: stratified on [near, far] plus samples around the observed depth.

Jitter comes from a counter-based integer hash of (seed, ray * K + k), written here in
torch and identically in every kernel backend, so all backends draw the same samples.

For ray r with K_s stratified and K_d surface samples:

.. math::
    z_k = n_r + \\frac{k + \\xi_k}{K_s} (f_r - n_r), \\quad
    z_j = lo_r + \\frac{j + \\xi_{K_s + j}}{K_d} (hi_r - lo_r)

with ``lo = clamp(d - band, n, f)``, ``hi = clamp(d + band, n, f)``. A ray whose depth is
missing (d <= 0) places its K_d extra samples stratified on [near, far] instead. The
K_s + K_d depths are returned sorted. With ``jitter=False`` every xi is 0.5.
"""
from __future__ import annotations

import torch

MASK32 = 0xFFFFFFFF
HASH_MUL = 0x45D9F3B
SEED_MUL = 0x61C88647
SEED_ADD = 0x3C6EF372


def seed_key(seed: int) -> int:
    """The 32-bit key that mixes ``seed`` into the hash (the same in every backend)."""
    return (int(seed) * SEED_MUL + SEED_ADD) & MASK32


def hash_uniform(key: int, idx: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """Uniform numbers in [0, 1) from the 32-bit hash of ``idx`` (int64) xor ``key``."""
    x = (idx & MASK32) ^ key
    x = (((x >> 16) ^ x) * HASH_MUL) & MASK32
    x = (((x >> 16) ^ x) * HASH_MUL) & MASK32
    x = (x >> 16) ^ x
    return (x >> 8).to(dtype) * (1.0 / 16777216.0)


def sample_along_rays(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                      n_stratified: int, n_surface: int, band: float,
                      seed: int = 0, jitter: bool = True) -> torch.Tensor:
    """Depths along each ray.

    Args:
        depth: (R,) observed depth, <= 0 where missing.
        near, far: (R,) per-ray bounds, near < far.
        n_stratified, n_surface: sample counts K_s, K_d.
        band: half width of the surface band (metres).
    Returns:
        (R, K_s + K_d) sorted depths in [near, far].
    """
    r = depth.shape[0]
    k = n_stratified + n_surface
    dt = depth.dtype
    idx = torch.arange(r * k, device=depth.device, dtype=torch.int64).view(r, k)
    if jitter:
        xi = hash_uniform(seed_key(seed), idx, dt)
    else:
        xi = torch.full((r, k), 0.5, dtype=dt, device=depth.device)
    near, far = near[:, None], far[:, None]
    ks = torch.arange(n_stratified, device=depth.device, dtype=dt)
    z_strat = near + (ks + xi[:, :n_stratified]) / n_stratified * (far - near)
    if n_surface == 0:
        return z_strat
    d = depth[:, None]
    valid = d > 0
    lo = torch.where(valid, torch.minimum(torch.maximum(d - band, near), far), near)
    hi = torch.where(valid, torch.minimum(torch.maximum(d + band, near), far), far)
    kd = torch.arange(n_surface, device=depth.device, dtype=dt)
    z_surf = lo + (kd + xi[:, n_stratified:]) / n_surface * (hi - lo)
    return torch.sort(torch.cat([z_strat, z_surf], dim=-1), dim=-1).values
