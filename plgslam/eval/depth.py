"""Depth L1 between rendered and observed depth maps."""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["depth_l1_cm"]


def depth_l1_cm(rendered, observed) -> float:
    """Mean |rendered - observed| in cm over pixels with valid observed depth (> 0, finite).

    rendered, observed: (..., H, W) metres (numpy or torch). NaN when no pixel is valid.
    """
    r, o = _np(rendered), _np(observed)
    if r.shape != o.shape:
        raise ValueError(f"rendered {r.shape} and observed {o.shape} differ in shape")
    valid = np.isfinite(o) & (o > 0)
    if not valid.any():
        return float("nan")
    diff = np.abs(r[valid] - o[valid])
    diff[~np.isfinite(diff)] = np.abs(o[valid][~np.isfinite(diff)])  # missing render = full error
    return float(diff.mean() * 100.0)


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)
