"""Warp ray sampling (no gradient; see :mod:`plgslam.kernels.warp.raysample`)."""
from __future__ import annotations

import torch

from ...kernels.reference.raysample import seed_key
from ...kernels.warp import raysample as K


def sample_along_rays(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                      n_stratified: int, n_surface: int, band: float,
                      seed: int = 0, jitter: bool = True) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.raysample.sample_along_rays`."""
    return K.sample(depth.detach(), near.detach(), far.detach(), int(n_stratified), int(n_surface),
                    float(band), seed_key(seed), bool(jitter))
