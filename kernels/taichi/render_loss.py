"""The fused render-loss in Taichi: compositing and the five rendering terms, a thread per ray, the
terms of :mod:`plgslam.kernels.reference.render_loss` and the backward of
:mod:`plgslam.kernels.warp.render_loss` (the reverse scan of :mod:`.composite` plus each sample's
direct SDF-term gradient)."""
import functools

import taichi as ti

from . import _runtime as rt
from .composite import sigmoid_func

_nd = ti.types.ndarray


def bands_func(D):
    """ti.func (s, z, D_obs, tr) -> (front, centre, tail, e): which SDF term a sample falls in (1 or
    0) and its band error s tr - (D - z)."""

    @ti.func
    def bands(s, zk, obs, tr):
        gap = ti.abs(zk - obs)
        front, centre, tail = D(0.0), D(0.0), D(0.0)
        if zk < obs - tr:
            front = 1
        if gap <= 0.4 * tr:
            centre = 1
        elif gap <= tr:
            tail = 1
        return front, centre, tail, s * tr - (obs - zk)

    return bands


@functools.lru_cache(maxsize=None)
def forward(dtype, serial: bool) -> rt.Launcher:
    """Launcher(sdf (R, K), rgb (R, K, 3), z (R, K), beta (1,), color (R, 3), depth (R,), mask (R,) u8,
    truncation, depth_out (R,), color_out (R, 3), trans (R, K), partial sums (R, 10))."""
    D = rt.ti_dtype(dtype)
    sigmoid, bands = sigmoid_func(D), bands_func(D)

    @ti.kernel
    def render_loss_fwd(sdf: _nd(dtype=D, ndim=2), rgb: _nd(dtype=D, ndim=3), z: _nd(dtype=D, ndim=2),
                        beta: _nd(dtype=D, ndim=1), color: _nd(dtype=D, ndim=2), depth: _nd(dtype=D, ndim=1),
                        mask: _nd(dtype=ti.u8, ndim=1), tr: D, depth_out: _nd(dtype=D, ndim=1),
                        color_out: _nd(dtype=D, ndim=2), trans: _nd(dtype=D, ndim=2), sums: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial)
        for r in range(sdf.shape[0]):
            b = beta[0]
            obs = depth[r]
            m = mask[r] != 0
            ok = m and obs > 0
            acc = D(0.0)
            d = D(0.0)
            col = ti.Vector.zero(D, 3)
            part = ti.Vector.zero(D, 10)       # numerators 0-4, counts 5-9
            for k in range(sdf.shape[1]):
                s, zk = sdf[r, k], z[r, k]
                sigma = sigmoid(-s / b) / b
                t = ti.exp(-acc)
                w = t * (1 - ti.exp(-sigma))
                trans[r, k] = t
                d += w * zk
                for i in ti.static(range(3)):
                    col[i] += w * rgb[r, k, i]
                acc += sigma
                if ok:
                    front, centre, tail, e = bands(s, zk, obs, tr)
                    part[2] += front * (s - 1) * (s - 1)
                    part[3] += centre * e * e
                    part[4] += tail * e * e
                    part[7] += front
                    part[8] += centre
                    part[9] += tail
            depth_out[r] = d
            for i in ti.static(range(3)):
                color_out[r, i] = col[i]
            if m:
                for i in ti.static(range(3)):
                    part[0] += (col[i] - color[r, i]) ** 2
                part[5] = 1
            if ok:
                part[1] = (d - obs) ** 2
                part[6] = 1
            for j in ti.static(range(10)):
                sums[r, j] = part[j]

    return rt.Launcher(render_loss_fwd)


@functools.lru_cache(maxsize=None)
def backward(dtype, serial: bool) -> rt.Launcher:
    """Launcher(sdf, rgb, z, beta, color, depth, mask, truncation, depth_r (R,), color_r (R, 3),
    trans (R, K), coef (5,), grad_depth (R,), grad_color (R, 3), grad_sdf (R, K), grad_rgb (R, K, 3),
    grad_beta (1,) zeros)."""
    D = rt.ti_dtype(dtype)
    sigmoid, bands = sigmoid_func(D), bands_func(D)

    @ti.kernel
    def render_loss_bwd(sdf: _nd(dtype=D, ndim=2), rgb: _nd(dtype=D, ndim=3), z: _nd(dtype=D, ndim=2),
                        beta: _nd(dtype=D, ndim=1), color: _nd(dtype=D, ndim=2), depth: _nd(dtype=D, ndim=1),
                        mask: _nd(dtype=ti.u8, ndim=1), tr: D, depth_r: _nd(dtype=D, ndim=1),
                        color_r: _nd(dtype=D, ndim=2), trans: _nd(dtype=D, ndim=2), coef: _nd(dtype=D, ndim=1),
                        gd: _nd(dtype=D, ndim=1), gc: _nd(dtype=D, ndim=2), gsdf: _nd(dtype=D, ndim=2),
                        grgb: _nd(dtype=D, ndim=3), gbeta: _nd(dtype=D, ndim=1)):
        ti.loop_config(serialize=serial)
        for r in range(sdf.shape[0]):
            b = beta[0]
            obs = depth[r]
            m = mask[r] != 0
            ok = m and obs > 0
            cc = D(0.0)
            cd = D(0.0)
            if m:
                cc = 2 * coef[0]
            if ok:
                cd = 2 * coef[1]
            gdr = gd[r] + cd * (depth_r[r] - obs)
            gcr = ti.Vector([gc[r, i] + cc * (color_r[r, i] - color[r, i]) for i in ti.static(range(3))])
            later = D(0.0)        # sum_{j>k} a_j w_j
            gb = D(0.0)
            k = sdf.shape[1] - 1
            while k >= 0:
                s, zk = sdf[r, k], z[r, k]
                g = sigmoid(-s / b)
                sigma = g / b
                e_sig = ti.exp(-sigma)
                t = trans[r, k]
                w = t * (1 - e_sig)
                a = gdr * zk
                for i in ti.static(range(3)):
                    a += gcr[i] * rgb[r, k, i]
                    grgb[r, k, i] = w * gcr[i]
                gsig = a * t * e_sig - later
                later += a * w
                dg = g * (1 - g)
                direct = D(0.0)
                if ok:
                    front, centre, tail, e = bands(s, zk, obs, tr)
                    direct = 2 * (coef[2] * front * (s - 1) + (coef[3] * centre + coef[4] * tail) * e * tr)
                gsdf[r, k] = direct - gsig * dg / (b * b)
                gb += gsig * (dg * s / (b * b * b) - g / (b * b))
                k -= 1
            ti.atomic_add(gbeta[0], gb)

    return rt.Launcher(render_loss_bwd)
