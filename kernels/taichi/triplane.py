"""Multi-level tri-plane bilinear sampling in Taichi: all levels and planes in one launch.

On CUDA a thread per (point n, channel c): neighbouring threads read neighbouring channels
of the packed channel-last (T, C) buffer (see ``kernels/layout.py``). On the CPU a thread
per point computes each plane's cell once and loops over the contiguous channels. Per level l and plane
(a, b) with lattice sizes (W, H) from the (P, 3) int32 table ``meta`` = [offset, H, W]:

.. math::
    out[n, lC + c] = \\sum_{(a,b)} \\mathrm{bilerp}(P_{l,ab}[:, :, c], u_a (W - 1), u_b (H - 1))

Cells follow the reference exactly: ``i0 = clamp(floor(s), 0, n - 2)``, ``frac = s - i0``;
points outside [0, 1]^3 give zero output and zero gradients. Every float literal is typed
(``D(0.0)``), so float64 kernels stay float64 whatever Taichi's ``default_fp`` is.
"""

import functools

import taichi as ti

from . import _runtime as rt

AXES = ((0, 1), (0, 2), (1, 2))  # (column axis, row axis) of planes xy, xz, yz
_nd = ti.types.ndarray


def _helpers(D, L: int, C: int):
    @ti.func
    def cell(u, n):
        """Lattice cell index and fraction of normalised coordinate u on n vertices."""
        s = u * ti.cast(n - 1, D)
        i0 = ti.min(ti.max(ti.floor(s), D(0.0)), ti.cast(n - 2, D))
        return ti.cast(i0, ti.i32), s - i0

    @ti.func
    def corner(meta: ti.template(), q, ua, ub):
        """Row of the lower-left texel of plane q, fractions along columns and rows, W, H."""
        h, w = meta[q, 1], meta[q, 2]
        c0, fc = cell(ua, w)
        r0, fr = cell(ub, h)
        return meta[q, 0] + r0 * w + c0, fc, fr, w, h

    @ti.func
    def point(pts: ti.template(), n):
        u = ti.Vector([pts[n, 0], pts[n, 1], pts[n, 2]])
        ok = (u[0] >= 0) & (u[0] <= 1) & (u[1] >= 0) & (u[1] <= 1) & (u[2] >= 0) & (u[2] <= 1)
        return u, ok

    @ti.func
    def fwd_point(pts: ti.template(), feat: ti.template(), meta: ti.template(), out: ti.template(), n, c_lo, c_hi):
        """out[n, l C + c] for every level l and channels c_lo <= c < c_hi."""
        u, ok = point(pts, n)
        for l in range(L):
            if ok:
                b0, fc0, fr0, w0, _h0 = corner(meta, 3 * l, u[0], u[1])
                b1, fc1, fr1, w1, _h1 = corner(meta, 3 * l + 1, u[0], u[2])
                b2, fc2, fr2, w2, _h2 = corner(meta, 3 * l + 2, u[1], u[2])
                for c in range(c_lo, c_hi):
                    out[n, l * C + c] = (bilerp(feat, b0, w0, fc0, fr0, c) + bilerp(feat, b1, w1, fc1, fr1, c)
                                         + bilerp(feat, b2, w2, fc2, fr2, c))
            else:
                for c in range(c_lo, c_hi):
                    out[n, l * C + c] = D(0.0)

    @ti.func
    def bilerp(feat: ti.template(), base, w, fc, fr, c):
        return (feat[base, c] * (1 - fc) * (1 - fr) + feat[base + 1, c] * fc * (1 - fr)
                + feat[base + w, c] * (1 - fc) * fr + feat[base + w + 1, c] * fc * fr)

    return corner, point, fwd_point


@functools.lru_cache(maxsize=None)
def forward(dtype, levels: int, channels: int, per_point: bool, serial: bool) -> rt.Launcher:
    """Launcher(points (N, 3), features (T, C), meta (P, 3) i32, out (N, L*C)).

    ``per_point``: a thread per point looping over channels (CPU: cells computed once per
    plane, contiguous channel loop); else a thread per (point, channel) (GPU)."""
    D, C = rt.ti_dtype(dtype), channels
    _corner, _point, fwd_point = _helpers(D, levels, C)

    @ti.kernel
    def triplane_fwd(pts: _nd(dtype=D, ndim=2), feat: _nd(dtype=D, ndim=2),
                     meta: _nd(dtype=ti.i32, ndim=2), out: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial)
        if ti.static(per_point):
            for n in range(pts.shape[0]):
                fwd_point(pts, feat, meta, out, n, 0, C)
        else:
            for n, c in ti.ndrange(pts.shape[0], C):
                fwd_point(pts, feat, meta, out, n, c, c + 1)

    return rt.Launcher(triplane_fwd)


def _bwd_point(D, L: int, C: int, need_points: bool, need_features: bool, private: bool, warp_sum: bool = False):
    """The backward of one point over channels c_lo <= c < c_hi, as a ti.func. ``private``: the
    feature gradient is block ``blk``'s own slice gfeat[blk] (plain loads and stores) and the
    point's row is written; else both scatter with atomics (``blk`` unused). ``warp_sum`` (CUDA,
    fp32, a thread per channel, C a multiple of 32): the 32 lanes of a warp, channels of one
    point, sum the point gradient by shuffles and one lane adds it (3 atomics a warp, not 96)."""
    corner, point, _fwd = _helpers(D, L, C)

    @ti.func
    def add_feat(g: ti.template(), blk, i, c, v):
        if ti.static(private):
            g[blk, i, c] = g[blk, i, c] + v           # not `+=`: Taichi makes that an atomic
        else:
            ti.atomic_add(g[i, c], v)

    @ti.func
    def bwd_point(pts: ti.template(), feat: ti.template(), meta: ti.template(), gout: ti.template(),
                  gfeat: ti.template(), gpts: ti.template(), n, c_lo, c_hi, blk):
        u, ok = point(pts, n)
        du = ti.Vector.zero(D, 3)
        if ok:
            for l in range(L):
                for p in ti.static(range(3)):
                    a, b = ti.static(AXES[p][0], AXES[p][1])
                    base, fc, fr, w, h = corner(meta, 3 * l + p, u[a], u[b])
                    da, db = D(0.0), D(0.0)
                    for c in range(c_lo, c_hi):
                        g = gout[n, l * C + c]
                        if ti.static(need_features):
                            add_feat(gfeat, blk, base, c, g * (1 - fc) * (1 - fr))
                            add_feat(gfeat, blk, base + 1, c, g * fc * (1 - fr))
                            add_feat(gfeat, blk, base + w, c, g * (1 - fc) * fr)
                            add_feat(gfeat, blk, base + w + 1, c, g * fc * fr)
                        if ti.static(need_points):
                            v00, v01 = feat[base, c], feat[base + 1, c]
                            v10, v11 = feat[base + w, c], feat[base + w + 1, c]
                            da += g * ((v01 - v00) * (1 - fr) + (v11 - v10) * fr)
                            db += g * ((v10 - v00) * (1 - fc) + (v11 - v01) * fc)
                    du[a] += da * (w - 1)
                    du[b] += db * (h - 1)
        if ti.static(need_points and warp_sum):     # every lane shuffles, whatever its point
            for k in ti.static(range(3)):
                v = du[k]
                for off in ti.static((16, 8, 4, 2, 1)):
                    v += ti.simt.warp.shfl_down_f32(ti.u32(0xFFFFFFFF), v, off)
                if ok and c_lo % 32 == 0:
                    ti.atomic_add(gpts[n, k], v)
        elif ti.static(need_points):
            if ok:
                for k in ti.static(range(3)):
                    if ti.static(private):
                        gpts[n, k] = du[k]
                    else:
                        ti.atomic_add(gpts[n, k], du[k])

    return bwd_point


def warp_sums(dtype, channels: int, per_point: bool) -> bool:
    """Whether the backward sums point gradients over a warp's lanes: a thread per (point,
    channel) on CUDA, fp32 (Taichi shuffles 32-bit values) and whole warps per point."""
    return not per_point and rt.ti_dtype(dtype) == ti.f32 and channels % 32 == 0


@functools.lru_cache(maxsize=None)
def backward(dtype, levels: int, channels: int, per_point: bool, serial: bool,
             need_points: bool, need_features: bool) -> rt.Launcher:
    """Launcher(points, features, meta, grad_out (N, L*C), grad_features (T, C) zeros,
    grad_points (N, 3) zeros); a gradient not needed may be any (1, 1) tensor of the dtype.
    Feature gradients scatter with atomics; point gradients reduce over channels (on CUDA in
    fp32 with C a multiple of 32, over each warp first: :func:`warp_sums`)."""
    D, C = rt.ti_dtype(dtype), channels
    shuffle = warp_sums(dtype, channels, per_point)
    bwd_point = _bwd_point(D, levels, C, need_points, need_features, private=False, warp_sum=shuffle)
    block = 128 if shuffle else None                    # whole warps: lane = channel mod 32

    @ti.kernel
    def triplane_bwd(pts: _nd(dtype=D, ndim=2), feat: _nd(dtype=D, ndim=2),
                     meta: _nd(dtype=ti.i32, ndim=2), gout: _nd(dtype=D, ndim=2),
                     gfeat: _nd(dtype=D, ndim=2), gpts: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial, block_dim=block)
        if ti.static(per_point):
            for n in range(pts.shape[0]):
                bwd_point(pts, feat, meta, gout, gfeat, gpts, n, 0, C, 0)
        else:
            for n, c in ti.ndrange(pts.shape[0], C):
                bwd_point(pts, feat, meta, gout, gfeat, gpts, n, c, c + 1, 0)

    return rt.Launcher(triplane_bwd)


@functools.lru_cache(maxsize=None)
def backward_private(dtype, levels: int, channels: int, need_points: bool) -> rt.Launcher:
    """CPU backward without atomics: Launcher(points, features, meta, grad_out, grad_private
    (B, T, C) zeros, grad_points (N, 3) zeros). Block b of B (one CPU thread each) takes the
    points b, b + B, ... and adds its feature gradients into its own slice grad_private[b]; the
    caller sums the B slices. Point gradients go straight to their row."""
    D, C = rt.ti_dtype(dtype), channels
    bwd_point = _bwd_point(D, levels, C, need_points, True, private=True)

    @ti.kernel
    def triplane_bwd_private(pts: _nd(dtype=D, ndim=2), feat: _nd(dtype=D, ndim=2),
                             meta: _nd(dtype=ti.i32, ndim=2), gout: _nd(dtype=D, ndim=2),
                             gpriv: _nd(dtype=D, ndim=3), gpts: _nd(dtype=D, ndim=2)):
        blocks = gpriv.shape[0]
        for blk in range(blocks):                       # the parallel loop: one block per thread
            n = blk
            while n < pts.shape[0]:
                bwd_point(pts, feat, meta, gout, gpriv, gpts, n, 0, C, blk)
                n += blocks

    return rt.Launcher(triplane_bwd_private)
