"""Multi-level tri-plane bilinear sampling, pure torch.

For a point with normalised box coordinates u in [0, 1]^3, level l, plane (a, b):

.. math::
    f_l(u) = \\sum_{(a,b) \\in \\{xy, xz, yz\\}} \\mathrm{bilerp}(P_{l,ab}, u_a (n_a - 1), u_b (n_b - 1))

and the output is ``concat_l f_l(u)`` of width ``L * C``. The cell of a lattice coordinate
s is ``i0 = clamp(floor(s), 0, n - 2)``, so a point on a texel border belongs to the cell
on its right and a point on the upper box face to the last cell; gradients follow that
cell. Points with any coordinate outside [0, 1] get zero features and zero gradients.
"""
from __future__ import annotations

import torch

from ..layout import PLANE_AXES, PlaneLayout


def _cell(s: torch.Tensor, n: int):
    i0 = torch.floor(s).clamp(0, n - 2)
    return i0.long(), s - i0


def triplane_sample(points: torch.Tensor, features: torch.Tensor, layout: PlaneLayout) -> torch.Tensor:
    """Sample every level and plane at ``points``.

    Args:
        points: (N, 3) normalised box coordinates in [0, 1].
        features: (T, C) the layout's packed planes.
        layout: the :class:`PlaneLayout` of ``features``.
    Returns:
        (N, L*C) features, zero for points outside the box.
    """
    inside = ((points >= 0) & (points <= 1)).all(dim=-1, keepdim=True)
    u = torch.where(inside, points, torch.zeros_like(points))
    levels = []
    for l, res in enumerate(layout.resolutions):
        acc = None
        for p, (a, b) in enumerate(PLANE_AXES):
            h, w = layout.plane_shapes[3 * l + p]
            off = layout.offsets[3 * l + p]
            c0, fc = _cell(u[:, a] * (res[a] - 1), w)
            r0, fr = _cell(u[:, b] * (res[b] - 1), h)
            base = off + r0 * w + c0
            fc, fr = fc[:, None], fr[:, None]
            at = lambda i: features.index_select(0, i)  # noqa: E731 (deterministic backward on CPU)
            val = (at(base) * (1 - fc) * (1 - fr) + at(base + 1) * fc * (1 - fr)
                   + at(base + w) * (1 - fc) * fr + at(base + w + 1) * fc * fr)
            acc = val if acc is None else acc + val
        levels.append(acc)
    out = torch.cat(levels, dim=-1)
    return torch.where(inside, out, torch.zeros_like(out))


def triplane_sample_grid_sample(points: torch.Tensor, planes_nchw: list, layout: PlaneLayout) -> torch.Tensor:
    """The ESLAM-style baseline: one ``F.grid_sample`` per plane and level.

    ``planes_nchw[l][p]`` is a (1, C, H, W) contiguous tensor. Equal to
    :func:`triplane_sample` for points strictly inside the box.
    """
    g = (points * 2 - 1).to(points.dtype)
    n = points.shape[0]
    levels = []
    for l in range(layout.num_levels):
        acc = 0
        for p, (a, b) in enumerate(PLANE_AXES):
            grid = torch.stack([g[:, a], g[:, b]], dim=-1).view(1, 1, n, 2)
            s = torch.nn.functional.grid_sample(planes_nchw[l][p], grid, mode="bilinear",
                                                padding_mode="zeros", align_corners=True)
            acc = acc + s[0, :, 0].t()
        levels.append(acc)
    return torch.cat(levels, dim=-1)
