"""Multi-level tri-plane bilinear sampling in Taichi: all levels and planes in one launch.

One thread per (point n, channel c) — neighbouring threads read neighbouring channels of
the packed channel-last (T, C) buffer (see ``kernels/layout.py``). Per level l and plane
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


def _helpers(D):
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
    def inside(u):
        return (u[0] >= 0) & (u[0] <= 1) & (u[1] >= 0) & (u[1] <= 1) & (u[2] >= 0) & (u[2] <= 1)

    return corner, inside


@functools.lru_cache(maxsize=None)
def forward(dtype, levels: int, channels: int, serial: bool) -> rt.Launcher:
    """Launcher(points (N, 3), features (T, C), meta (P, 3) i32, out (N, L*C))."""
    D, L, C = rt.ti_dtype(dtype), levels, channels
    corner, inside = _helpers(D)

    @ti.kernel
    def triplane_fwd(pts: _nd(dtype=D, ndim=2), feat: _nd(dtype=D, ndim=2),
                     meta: _nd(dtype=ti.i32, ndim=2), out: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial)
        for n, c in ti.ndrange(pts.shape[0], C):
            u = ti.Vector([pts[n, 0], pts[n, 1], pts[n, 2]])
            ok = inside(u)
            for l in ti.static(range(L)):
                acc = D(0.0)
                if ok:
                    for p in ti.static(range(3)):
                        base, fc, fr, w, _h = corner(meta, 3 * l + p, u[ti.static(AXES[p][0])],
                                                     u[ti.static(AXES[p][1])])
                        acc += (feat[base, c] * (1 - fc) * (1 - fr) + feat[base + 1, c] * fc * (1 - fr)
                                + feat[base + w, c] * (1 - fc) * fr + feat[base + w + 1, c] * fc * fr)
                out[n, l * C + c] = acc

    return rt.Launcher(triplane_fwd)


@functools.lru_cache(maxsize=None)
def backward(dtype, levels: int, channels: int, serial: bool, need_points: bool, need_features: bool):
    """Launcher(points, features, meta, grad_out (N, L*C), grad_features (T, C) zeros,
    grad_points (N, 3) zeros); a gradient not needed may be any (1, 1) tensor of the dtype."""
    D, L, C = rt.ti_dtype(dtype), levels, channels
    corner, inside = _helpers(D)

    @ti.kernel
    def triplane_bwd(pts: _nd(dtype=D, ndim=2), feat: _nd(dtype=D, ndim=2),
                     meta: _nd(dtype=ti.i32, ndim=2), gout: _nd(dtype=D, ndim=2),
                     gfeat: _nd(dtype=D, ndim=2), gpts: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial)
        for n, c in ti.ndrange(pts.shape[0], C):
            u = ti.Vector([pts[n, 0], pts[n, 1], pts[n, 2]])
            if inside(u):
                du = ti.Vector.zero(D, 3)
                for l in ti.static(range(L)):
                    g = gout[n, l * C + c]
                    for p in ti.static(range(3)):
                        a, b = ti.static(AXES[p][0], AXES[p][1])
                        base, fc, fr, w, h = corner(meta, 3 * l + p, u[a], u[b])
                        if ti.static(need_features):
                            ti.atomic_add(gfeat[base, c], g * (1 - fc) * (1 - fr))
                            ti.atomic_add(gfeat[base + 1, c], g * fc * (1 - fr))
                            ti.atomic_add(gfeat[base + w, c], g * (1 - fc) * fr)
                            ti.atomic_add(gfeat[base + w + 1, c], g * fc * fr)
                        if ti.static(need_points):
                            v00, v01 = feat[base, c], feat[base + 1, c]
                            v10, v11 = feat[base + w, c], feat[base + w + 1, c]
                            du[a] += g * ((v01 - v00) * (1 - fr) + (v11 - v10) * fr) * (w - 1)
                            du[b] += g * ((v10 - v00) * (1 - fc) + (v11 - v01) * fc) * (h - 1)
                if ti.static(need_points):
                    for k in ti.static(range(3)):
                        ti.atomic_add(gpts[n, k], du[k])

    return rt.Launcher(triplane_bwd)
