"""Taichi ray sampling (no gradient): the reference's hash and sample placement, sorted."""
from __future__ import annotations

import torch

from ...kernels.reference.raysample import seed_key
from ...kernels.taichi import _runtime as rt
from ...kernels.taichi import raysample as K


def sample_along_rays(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                      n_stratified: int, n_surface: int, band: float,
                      seed: int = 0, jitter: bool = True) -> torch.Tensor:
    """depth, near, far (R,) -> (R, K_s + K_d) sorted depths in [near, far].
    Same contract and values as ``plgslam.kernels.reference.raysample.sample_along_rays``."""
    depth, near, far = (t.detach().contiguous() for t in (depth, near, far))
    out = depth.new_empty(depth.shape[0], n_stratified + n_surface)
    if out.numel():
        rt.ensure(depth.device)
        K.sample(depth.dtype, bool(jitter), rt.serial(out.numel()))(
            depth, near, far, out, int(n_stratified), int(n_surface), float(band), seed_key(seed))
    return out
