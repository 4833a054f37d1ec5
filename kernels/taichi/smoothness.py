"""Tri-plane feature smoothness loss in Taichi (PLGSLAM eq. L_smooth) over the regions
of all planes in one launch: the forward has a thread per texel (a channel loop, one float64
atomic per texel), the backward a thread per (texel, channel).

.. math::
    L = \\frac{1}{\\sum_p h_p w_p} \\sum_p \\sum_{(r,c)}
        \\|F_p(r+1, c) - F_p(r, c)\\|^2 + \\|F_p(r, c+1) - F_p(r, c)\\|^2

``table`` (P, 6) int32 rows are [offset, W, r0, c0, h, w] per plane; ``starts`` (P + 1)
int32 are prefix sums of the per-plane item counts (h w in the forward, (h+1)(w+1) —
the region plus its lower and right neighbours — in the backward; 0 for skipped planes).
The backward gathers (no atomics, deterministic).
"""
import functools

import taichi as ti

from . import _runtime as rt

_nd = ti.types.ndarray


@ti.func
def _plane_of(starts: ti.template(), i):
    """Index p of the plane whose item range [starts[p], starts[p+1]) holds item i."""
    p = 0
    while p + 2 < starts.shape[0] and i >= starts[p + 1]:
        p += 1
    return p


@functools.lru_cache(maxsize=None)
def forward(dtype, serial: bool) -> rt.Launcher:
    """Launcher(features (T, C), table (P, 6), starts (P+1,), n_items i32, total (1,) f64 zeros)."""
    D = rt.ti_dtype(dtype)

    @ti.kernel
    def smooth_fwd(feat: _nd(dtype=D, ndim=2), table: _nd(dtype=ti.i32, ndim=2),
                   starts: _nd(dtype=ti.i32, ndim=1), n_items: ti.i32, total: _nd(dtype=ti.f64, ndim=1)):
        ti.loop_config(serialize=serial)
        for i in range(n_items):
            p = _plane_of(starts, i)
            q = i - starts[p]
            w, big_w = table[p, 5], table[p, 1]
            t = table[p, 0] + (table[p, 2] + q // w) * big_w + table[p, 3] + q % w
            acc = D(0.0)
            for c in range(feat.shape[1]):
                f = feat[t, c]
                dr = feat[t + big_w, c] - f
                dc = feat[t + 1, c] - f
                acc += dr * dr + dc * dc
            ti.atomic_add(total[0], ti.cast(acc, ti.f64))

    return rt.Launcher(smooth_fwd)


@functools.lru_cache(maxsize=None)
def backward(dtype, serial: bool) -> rt.Launcher:
    """Launcher(features, table, starts (window counts), n_items i32, grad_loss (1,),
    count i32, grad_features (T, C) zeros)."""
    D = rt.ti_dtype(dtype)

    @ti.kernel
    def smooth_bwd(feat: _nd(dtype=D, ndim=2), table: _nd(dtype=ti.i32, ndim=2),
                   starts: _nd(dtype=ti.i32, ndim=1), n_items: ti.i32, gloss: _nd(dtype=D, ndim=1),
                   count: ti.i32, gfeat: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial)
        scale = 2 * gloss[0] / ti.cast(count, D)
        for i, c in ti.ndrange(n_items, feat.shape[1]):
            p = _plane_of(starts, i)
            q = i - starts[p]
            big_w, h, w = table[p, 1], table[p, 4], table[p, 5]
            rr, cc = q // (w + 1), q % (w + 1)
            t = table[p, 0] + (table[p, 2] + rr) * big_w + table[p, 3] + cc
            f = feat[t, c]
            g = D(0.0)
            if cc < w:
                if rr >= 1:
                    g += f - feat[t - big_w, c]
                if rr < h:
                    g -= feat[t + big_w, c] - f
            if rr < h:
                if cc >= 1:
                    g += f - feat[t - 1, c]
                if cc < w:
                    g -= feat[t + 1, c] - f
            gfeat[t, c] = scale * g

    return rt.Launcher(smooth_bwd)
