"""Feature smoothness loss on tri-planes (PLGSLAM eq. L_smooth), pure torch.

Over a rectangle of texels on each plane (rows r0..r0+h-1, columns c0..c0+w-1):

.. math::
    L = \\frac{1}{\\sum_p h_p w_p} \\sum_p \\sum_{(r,c)}
        \\|F_p(r+1, c) - F_p(r, c)\\|^2 + \\|F_p(r, c+1) - F_p(r, c)\\|^2

Planes with h = 0 or w = 0 are skipped.
"""
from __future__ import annotations

import torch

from ..layout import PlaneLayout


def smoothness_loss(features: torch.Tensor, layout: PlaneLayout, regions: torch.Tensor) -> torch.Tensor:
    """Args: features (T, C); regions (P, 4) int64 rows [r0, c0, h, w], one per plane.
    Returns: () mean squared neighbour difference.

    The windows' texels (with their lower and right neighbours) are gathered by one
    ``index_select``, whose backward adds into one gradient of the features; slicing the packed
    buffer per plane instead would fill a zero gradient of all T texels per slice."""
    rows, shapes = [], []
    for p, (r0, c0, h, w) in enumerate(regions.tolist()):
        if h == 0 or w == 0:
            continue
        width = layout.plane_shapes[p][1]
        r = torch.arange(r0, r0 + h + 1, dtype=torch.int64)
        c = torch.arange(c0, c0 + w + 1, dtype=torch.int64)
        rows.append((layout.offsets[p] + r[:, None] * width + c[None, :]).reshape(-1))
        shapes.append((h, w))
    if not shapes:
        return features.new_zeros(())
    texels = features.index_select(0, torch.cat(rows).to(features.device))
    total, count = features.new_zeros(()), 0
    for (h, w), win in zip(shapes, texels.split([(h + 1) * (w + 1) for h, w in shapes])):
        win = win.view(h + 1, w + 1, -1)
        d_row = win[1:, :w] - win[:-1, :w]
        d_col = win[:h, 1:] - win[:h, :-1]
        total = total + d_row.pow(2).sum() + d_col.pow(2).sum()
        count += h * w
    return total / count


def random_regions(layout: PlaneLayout, size: int, generator=None, planes=None) -> torch.Tensor:
    """(P, 4) random square regions of side <= ``size`` on the planes in ``planes``
    (default: all); the others get h = w = 0."""
    rows = []
    for p, (h, w) in enumerate(layout.plane_shapes):
        if planes is not None and p not in planes:
            rows.append((0, 0, 0, 0))
            continue
        sh, sw = min(size, h - 1), min(size, w - 1)
        r0 = int(torch.randint(0, h - sh, (1,), generator=generator))
        c0 = int(torch.randint(0, w - sw, (1,), generator=generator))
        rows.append((r0, c0, sh, sw))
    return torch.tensor(rows, dtype=torch.int64)
