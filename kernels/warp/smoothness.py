"""Tri-plane smoothness loss in Warp: a thread per (region texel, channel).

For texel t = offset + r W + c of a region and channel ch the forward writes
``(F[t+W] - F[t])^2 + (F[t+1] - F[t])^2`` into a (M, C) buffer that torch sums; the backward
scatters ``2 s (F[t+W] - F[t])`` and ``2 s (F[t+1] - F[t])`` with atomics (s = dL / M).

Regions are described by an int32 table, one row per plane with h, w > 0:
``[first texel index m, plane offset, plane W, r0, c0, w]``; the rows of a region are
consecutive in m, so texel m of row p sits at region row ``(m - m_p) // w``.
"""

import functools

import torch
import warp as wp

from . import _runtime as R
from ..transfer import upload


def region_table(offsets, widths, regions: torch.Tensor, device) -> tuple[torch.Tensor, int]:
    """(U, 6) int32 table on ``device`` of the used planes and the texel count M.

    offsets, widths: per plane of the layout; regions: (P, 4) int64 CPU [r0, c0, h, w]."""
    rows, m = [], 0
    for p, (r0, c0, h, w) in enumerate(regions.tolist()):
        if h > 0 and w > 0:
            rows.append((m, offsets[p], widths[p], r0, c0, w))
            m += h * w
    table = upload(rows or [(0, 0, 1, 0, 0, 1)], torch.int32, device)
    return table, m


@functools.lru_cache(maxsize=None)
def _texel():
    @wp.func
    def texel(table: wp.array2d(dtype=wp.int32), m: int):
        """Buffer row of region texel m and its plane width."""
        p = int(0)
        while p + 1 < table.shape[0] and m >= table[p + 1, 0]:
            p += 1
        i = m - table[p, 0]
        w = table[p, 5]
        width = table[p, 2]
        return table[p, 1] + (table[p, 3] + i // w) * width + table[p, 4] + i % w, width

    return texel


@functools.lru_cache(maxsize=None)
def forward_kernel(D):
    """Kernel (features (T,C), table (U,6)) -> squared differences (M, C); dim (M, C)."""
    texel = _texel()

    @wp.kernel(enable_backward=False, module="unique", name=f"smoothness_forward_{D.__name__}")
    def smoothness_forward(features: wp.array2d(dtype=D), table: wp.array2d(dtype=wp.int32),
                           squares: wp.array2d(dtype=D)):
        m, c = wp.tid()
        t, width = texel(table, m)
        f = features[t, c]
        d_row = features[t + width, c] - f
        d_col = features[t + 1, c] - f
        squares[m, c] = d_row * d_row + d_col * d_col

    return smoothness_forward


@functools.lru_cache(maxsize=None)
def backward_kernel(D):
    """Kernel (features, table, scale (1,) = 2 dL / M) -> atomics into grad_features (T, C)."""
    texel = _texel()

    @wp.kernel(enable_backward=False, module="unique", name=f"smoothness_backward_{D.__name__}")
    def smoothness_backward(features: wp.array2d(dtype=D), table: wp.array2d(dtype=wp.int32),
                            scale: wp.array(dtype=D), grad_features: wp.array2d(dtype=D)):
        m, c = wp.tid()
        t, width = texel(table, m)
        f = features[t, c]
        g_row = scale[0] * (features[t + width, c] - f)
        g_col = scale[0] * (features[t + 1, c] - f)
        wp.atomic_add(grad_features, t + width, c, g_row)
        wp.atomic_add(grad_features, t + 1, c, g_col)
        wp.atomic_add(grad_features, t, c, -(g_row + g_col))

    return smoothness_backward


def forward(features: torch.Tensor, table: torch.Tensor, count: int) -> torch.Tensor:
    """() loss: the sum of squared neighbour differences over ``count`` region texels / max(count, 1)."""
    squares = torch.empty(count, features.shape[1], dtype=features.dtype, device=features.device)
    R.launch(forward_kernel(R.float_type(features)), (count, features.shape[1]),
             [R.arr(features), R.arr(table), R.arr(squares)], features.device)
    return squares.sum() / max(count, 1)


def backward(features: torch.Tensor, table: torch.Tensor, count: int, grad_loss: torch.Tensor) -> torch.Tensor:
    """(T, C) gradient of the loss for the () upstream gradient ``grad_loss``."""
    grad = torch.zeros_like(features)
    scale = (grad_loss * (2.0 / max(count, 1))).reshape(1).to(features.dtype)
    R.launch(backward_kernel(R.float_type(features, scale)), (count, features.shape[1]),
             [R.arr(features), R.arr(table), R.arr(scale), R.arr(grad)], features.device)
    return grad
