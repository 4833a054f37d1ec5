"""The fused render-loss in Warp: compositing and the five rendering terms, one kernel per
direction (a thread per ray), with the terms of :mod:`plgslam.kernels.reference.render_loss`.

Forward: each ray's scan gives its depth and colour (and saves T_k, as :mod:`.composite` does)
and its share of the five terms' sums and counts, written to row r of an (R, 10) buffer that
torch sums (no atomics). Backward: with c_i = dL/dloss * w_i / max(count_i, 1), the upstream
gradients of the ray's depth and colour become

.. math:: \\bar d = \\bar d_{ext} + 2 c_d (\\hat d - D), \\quad \\bar c = \\bar c_{ext} + 2 c_c (\\hat c - C)

(the first only where D > 0 and the mask holds), the reverse scan of :mod:`.composite` turns
them into SDF, colour and beta gradients, and each sample adds its SDF terms' direct gradient.
"""
import functools

import torch
import warp as wp

from . import _runtime as R
from .composite import adjoint_func, scan_func


@functools.lru_cache(maxsize=None)
def bands_func(D):
    """wp.func (s, z, D_obs, tr) -> (front, centre, tail, e): which SDF term a sample falls in (1 or 0:
    in front of the band, its centre 0.4 tr, the rest of it) and its band error s tr - (D - z)."""

    @wp.func
    def bands(s: D, zk: D, obs: D, tr: D):
        gap = wp.abs(zk - obs)
        centre = wp.where(gap <= D(0.4) * tr, D(1.0), D(0.0))
        tail = wp.where(gap <= tr, D(1.0), D(0.0)) - centre
        return wp.where(zk < obs - tr, D(1.0), D(0.0)), centre, tail, s * tr - (obs - zk)

    return bands


@functools.lru_cache(maxsize=None)
def forward_kernel(D):
    """Kernel -> depth (R,), color (R, 3), trans (R, K), partial sums (R, 10): 5 terms, 5 counts."""
    scan, bands = scan_func(D), bands_func(D)

    @wp.kernel(enable_backward=False, module="unique", name=f"render_loss_forward_{D.__name__}")
    def render_loss_forward(sdf: wp.array2d(dtype=D), rgb: wp.array3d(dtype=D), z: wp.array2d(dtype=D),
                            beta: wp.array(dtype=D), color: wp.array2d(dtype=D), depth: wp.array(dtype=D),
                            mask: wp.array(dtype=wp.uint8), tr: D, depth_out: wp.array(dtype=D),
                            color_out: wp.array2d(dtype=D), trans: wp.array2d(dtype=D), sums: wp.array2d(dtype=D)):
        r = wp.tid()
        b = beta[0]
        obs = depth[r]
        m = mask[r] != wp.uint8(0)
        ok = m and obs > D(0.0)
        acc = D(0.0)
        d, c0, c1, c2 = D(0.0), D(0.0), D(0.0), D(0.0)
        fs, n_fs, ce, n_ce, ta, n_ta = D(0.0), D(0.0), D(0.0), D(0.0), D(0.0), D(0.0)
        for k in range(sdf.shape[1]):
            s = sdf[r, k]
            zk = z[r, k]
            t, w, acc = scan(s, b, acc)
            trans[r, k] = t
            d += w * zk
            c0 += w * rgb[r, k, 0]
            c1 += w * rgb[r, k, 1]
            c2 += w * rgb[r, k, 2]
            if ok:
                front, centre, tail, e = bands(s, zk, obs, tr)
                fs += front * (s - D(1.0)) * (s - D(1.0))
                ce += centre * e * e
                ta += tail * e * e
                n_fs += front
                n_ce += centre
                n_ta += tail
        depth_out[r] = d
        color_out[r, 0] = c0
        color_out[r, 1] = c1
        color_out[r, 2] = c2
        if m:
            e0, e1, e2 = c0 - color[r, 0], c1 - color[r, 1], c2 - color[r, 2]
            sums[r, 0] = e0 * e0 + e1 * e1 + e2 * e2
            sums[r, 5] = D(1.0)
        else:
            sums[r, 0] = D(0.0)
            sums[r, 5] = D(0.0)
        if ok:
            sums[r, 1] = (d - obs) * (d - obs)
            sums[r, 6] = D(1.0)
        else:
            sums[r, 1] = D(0.0)
            sums[r, 6] = D(0.0)
        sums[r, 2] = fs
        sums[r, 3] = ce
        sums[r, 4] = ta
        sums[r, 7] = n_fs
        sums[r, 8] = n_ce
        sums[r, 9] = n_ta

    return render_loss_forward


@functools.lru_cache(maxsize=None)
def backward_kernel(D):
    """Kernel -> grad_sdf (R, K), grad_rgb (R, K, 3), per-ray beta gradients (R,)."""
    adjoint, bands = adjoint_func(D), bands_func(D)

    @wp.kernel(enable_backward=False, module="unique", name=f"render_loss_backward_{D.__name__}")
    def render_loss_backward(sdf: wp.array2d(dtype=D), rgb: wp.array3d(dtype=D), z: wp.array2d(dtype=D),
                             beta: wp.array(dtype=D), color: wp.array2d(dtype=D), depth: wp.array(dtype=D),
                             mask: wp.array(dtype=wp.uint8), tr: D, depth_r: wp.array(dtype=D),
                             color_r: wp.array2d(dtype=D), trans: wp.array2d(dtype=D), coef: wp.array(dtype=D),
                             grad_depth: wp.array(dtype=D), grad_color: wp.array2d(dtype=D),
                             grad_sdf: wp.array2d(dtype=D), grad_rgb: wp.array3d(dtype=D),
                             grad_beta_per_ray: wp.array(dtype=D)):
        r = wp.tid()
        b = beta[0]
        obs = depth[r]
        m = mask[r] != wp.uint8(0)
        ok = m and obs > D(0.0)
        cc, cd = D(0.0), D(0.0)   # the colour and depth terms' factors on this ray
        if m:
            cc = D(2.0) * coef[0]
        if ok:
            cd = D(2.0) * coef[1]
        gd = grad_depth[r] + cd * (depth_r[r] - obs)
        gc0 = grad_color[r, 0] + cc * (color_r[r, 0] - color[r, 0])
        gc1 = grad_color[r, 1] + cc * (color_r[r, 1] - color[r, 1])
        gc2 = grad_color[r, 2] + cc * (color_r[r, 2] - color[r, 2])
        suffix = D(0.0)  # sum_{j>k} a_j w_j
        gb = D(0.0)
        K = sdf.shape[1]
        for i in range(K):
            k = K - 1 - i
            s = sdf[r, k]
            zk = z[r, k]
            a = gd * zk + gc0 * rgb[r, k, 0] + gc1 * rgb[r, k, 1] + gc2 * rgb[r, k, 2]
            w, ds, db, suffix = adjoint(s, b, trans[r, k], a, suffix)
            if ok:
                front, centre, tail, e = bands(s, zk, obs, tr)
                ds += D(2.0) * (coef[2] * front * (s - D(1.0)) + (coef[3] * centre + coef[4] * tail) * e * tr)
            grad_sdf[r, k] = ds
            gb += db
            grad_rgb[r, k, 0] = gc0 * w
            grad_rgb[r, k, 1] = gc1 * w
            grad_rgb[r, k, 2] = gc2 * w
        grad_beta_per_ray[r] = gb

    return render_loss_backward


def forward(sdf, rgb, z, beta, color, depth, mask, truncation: float):
    """-> depth (R,), color (R, 3), trans (R, K), sums (10,): the 5 terms' numerators, then counts."""
    D = R.float_type(sdf, rgb, z, beta, color, depth)
    n_rays, k = sdf.shape
    new = functools.partial(torch.empty, dtype=sdf.dtype, device=sdf.device)
    depth_r, color_r, trans, partial = new(n_rays), new(n_rays, 3), new(n_rays, k), new(n_rays, 10)
    m8 = mask.to(torch.uint8)
    R.launch(forward_kernel(D), n_rays,
             [R.arr(sdf), R.arr(rgb), R.arr(z), R.arr(beta.reshape(1)), R.arr(color), R.arr(depth), R.arr(m8),
              D(truncation), R.arr(depth_r), R.arr(color_r), R.arr(trans), R.arr(partial)], sdf.device)
    return depth_r, color_r, trans, partial.sum(0)


def backward(sdf, rgb, z, beta, color, depth, mask, truncation: float, depth_r, color_r, trans, coef,
             grad_depth, grad_color):
    """Gradients (grad_sdf (R, K), grad_rgb (R, K, 3), grad_beta ()) for the per-term factors
    ``coef`` (5,) and the upstream gradients of the rendered depth (R,) and colour (R, 3)."""
    D = R.float_type(sdf, rgb, z, beta, color, depth)
    n_rays = sdf.shape[0]
    grad_sdf, grad_rgb = torch.empty_like(sdf), torch.empty_like(rgb)
    per_ray = torch.empty(n_rays, dtype=sdf.dtype, device=sdf.device)
    m8 = mask.to(torch.uint8)
    R.launch(backward_kernel(D), n_rays,
             [R.arr(sdf), R.arr(rgb), R.arr(z), R.arr(beta.reshape(1)), R.arr(color), R.arr(depth), R.arr(m8),
              D(truncation), R.arr(depth_r), R.arr(color_r), R.arr(trans), R.arr(coef.contiguous()),
              R.arr(grad_depth.contiguous()), R.arr(grad_color.contiguous()),
              R.arr(grad_sdf), R.arr(grad_rgb), R.arr(per_ray)], sdf.device)
    return grad_sdf, grad_rgb, per_ray.sum()
