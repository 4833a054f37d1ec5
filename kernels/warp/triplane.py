"""Multi-level tri-plane bilinear sampling in Warp: every level and plane in one launch.

Layout and conventions are those of :mod:`plgslam.kernels.layout` and the torch reference
(:mod:`plgslam.kernels.reference.triplane`): plane p of level l is rows
``meta[3l+p, 0] + r * W + c`` of the channel-last buffer ``features`` (T, C), the cell of a
lattice coordinate s = u (n - 1) is ``i0 = clamp(floor(s), 0, n - 2)`` with ``frac = s - i0``,
and a point with any coordinate outside [0, 1] gives zero features and zero gradients.

CUDA threads: one per (point, level, lane); lane j handles channels j, j + lanes, j + 2 lanes,
... so neighbouring threads read neighbouring channels (coalesced). The CUDA backward with
feature gradients runs a block of 32 lanes per (point, level), which sums its lanes' point
gradients before one atomic add per coordinate (:func:`backward_block_kernel`).

CPU (:func:`vector_path`): a thread per point holds the C channels of a texel as one Warp
vector, which the compiler turns into SIMD loads and arithmetic, and the points are split into
ranges launched from several host threads (:func:`plgslam.kernels.warp._runtime.launch_ranges`;
a Warp CPU launch runs on one thread); each range adds its feature gradients into its own copy.
"""

import functools
import os

import torch
import warp as wp

from . import _runtime as R


#: threads per (point, level) on CUDA of the forward and of the backward to the points alone,
#: capped at C; tunable (env PLGSLAM_WARP_LANES). 4 was the fastest, or within 6 % of 8, in an
#: earlier sweep of 1 to 32 lanes on an H200. With feature gradients the CUDA backward takes
#: blocks of BLOCK lanes instead: on an H100 at 80k points, 0.56 ms for both gradients and 0.42
#: for the features alone against 0.74 and 0.65 with 4 lanes, but 0.46 for the points alone
#: against 0.22 (scratch measurement, see docs/benchmarks.md).
CUDA_LANES = int(os.environ.get("PLGSLAM_WARP_LANES", "4"))
#: at most this many bytes of per-range feature-gradient copies in the CPU backward
PRIVATE_BYTES = 256 * 2 ** 20


def vector_path(device: torch.device) -> bool:
    """Whether the kernels over channel vectors serve ``device`` (the CPU)."""
    return device.type == "cpu"


def lanes_for(channels: int, device: torch.device) -> int:
    """Threads per (point, level) of the lane kernels: 1 on CPU, else CUDA_LANES capped at C."""
    if device.type != "cuda":
        return 1
    return max(1, min(channels, CUDA_LANES))


@functools.lru_cache(maxsize=None)
def _funcs(D):
    """Device functions for scalar type D."""

    @wp.func
    def cell(s: D, n: int):
        """Cell index i0 = clamp(floor(s), 0, n - 2) and the fraction s - i0."""
        i0 = wp.clamp(wp.floor(s), D(0.0), D(n - 2))
        return int(i0), s - i0

    @wp.func
    def inside(x: D, y: D, z: D):
        lo, hi = D(0.0), D(1.0)
        return x >= lo and x <= hi and y >= lo and y <= hi and z >= lo and z <= hi

    @wp.func
    def corner(meta: wp.array2d(dtype=wp.int32), p: int, ua: D, ub: D):
        """Row of the lower-left texel of plane p, its width and height, the two fractions."""
        h = meta[p, 1]
        w = meta[p, 2]
        c0, fc = cell(ua * D(w - 1), w)
        r0, fr = cell(ub * D(h - 1), h)
        return meta[p, 0] + r0 * w + c0, w, h, fc, fr

    @wp.func
    def plane_cell(meta: wp.array2d(dtype=wp.int32), p: int, ua: D, ub: D):
        """Row of the lower-left texel, the plane width and the two fractions of a point."""
        base, w, _h, fc, fr = corner(meta, p, ua, ub)
        return base, w, fc, fr

    @wp.func
    def bilerp(f: wp.array2d(dtype=D), base: int, w: int, c: int, fc: D, fr: D):
        one = D(1.0)
        return (f[base, c] * (one - fc) * (one - fr) + f[base + 1, c] * fc * (one - fr)
                + f[base + w, c] * (one - fc) * fr + f[base + w + 1, c] * fc * fr)

    return cell, inside, plane_cell, bilerp, corner


@functools.lru_cache(maxsize=None)
def forward_kernel(D):
    """Kernel (points (N,3), features (T,C), meta (P,3) int32, lanes, out (N, L*C)), dim (N, L, lanes)."""
    _, inside, plane_cell, bilerp, _ = _funcs(D)

    @wp.kernel(enable_backward=False, module="unique", name=f"triplane_forward_{D.__name__}")
    def triplane_forward(points: wp.array2d(dtype=D), features: wp.array2d(dtype=D),
                         meta: wp.array2d(dtype=wp.int32), lanes: int, out: wp.array2d(dtype=D)):
        n, l, c = wp.tid()
        C = features.shape[1]
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        if not inside(x, y, z):
            while c < C:
                out[n, l * C + c] = D(0.0)
                c += lanes
            return
        b0, w0, fc0, fr0 = plane_cell(meta, 3 * l + 0, x, y)
        b1, w1, fc1, fr1 = plane_cell(meta, 3 * l + 1, x, z)
        b2, w2, fc2, fr2 = plane_cell(meta, 3 * l + 2, y, z)
        while c < C:
            v = bilerp(features, b0, w0, c, fc0, fr0) + bilerp(features, b1, w1, c, fc1, fr1)
            out[n, l * C + c] = v + bilerp(features, b2, w2, c, fc2, fr2)
            c += lanes

    return triplane_forward


@functools.lru_cache(maxsize=None)
def _grad_funcs(D):
    """The backward's device function for scalar type D: ``level_grad``."""
    _, _, plane_cell, _, _ = _funcs(D)

    @wp.func
    def scatter(gf: wp.array2d(dtype=D), base: int, w: int, c: int, fc: D, fr: D, g: D):
        one = D(1.0)
        wp.atomic_add(gf, base, c, g * (one - fc) * (one - fr))
        wp.atomic_add(gf, base + 1, c, g * fc * (one - fr))
        wp.atomic_add(gf, base + w, c, g * (one - fc) * fr)
        wp.atomic_add(gf, base + w + 1, c, g * fc * fr)

    @wp.func
    def slopes(f: wp.array2d(dtype=D), base: int, w: int, c: int, fc: D, fr: D):
        """d bilerp / d fc and d bilerp / d fr."""
        one = D(1.0)
        f00, f01 = f[base, c], f[base + 1, c]
        f10, f11 = f[base + w, c], f[base + w + 1, c]
        return (f01 - f00) * (one - fr) + (f11 - f10) * fr, (f10 - f00) * (one - fc) + (f11 - f01) * fc

    @wp.func
    def level_grad(points: wp.array2d(dtype=D), features: wp.array2d(dtype=D), meta: wp.array2d(dtype=wp.int32),
                   grad_out: wp.array2d(dtype=D), n: int, l: int, c: int, lanes: int,
                   want_features: int, want_points: int, grad_features: wp.array2d(dtype=D)):
        """Level l of point n over channels c, c + lanes, ...: adds the feature gradients and
        returns this thread's share of d/dpoints (the channel sums of g * slope * (size - 1))."""
        C = features.shape[1]
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        b0, w0, fc0, fr0 = plane_cell(meta, 3 * l + 0, x, y)
        b1, w1, fc1, fr1 = plane_cell(meta, 3 * l + 1, x, z)
        b2, w2, fc2, fr2 = plane_cell(meta, 3 * l + 2, y, z)
        # per plane, the channel sums of g * d(bilerp)/d(fc) and g * d(bilerp)/d(fr)
        ac0, ar0, ac1, ar1, ac2, ar2 = D(0.0), D(0.0), D(0.0), D(0.0), D(0.0), D(0.0)
        while c < C:
            g = grad_out[n, l * C + c]
            if want_features != 0:
                scatter(grad_features, b0, w0, c, fc0, fr0, g)
                scatter(grad_features, b1, w1, c, fc1, fr1, g)
                scatter(grad_features, b2, w2, c, fc2, fr2, g)
            if want_points != 0:
                dc0, dr0 = slopes(features, b0, w0, c, fc0, fr0)
                dc1, dr1 = slopes(features, b1, w1, c, fc1, fr1)
                dc2, dr2 = slopes(features, b2, w2, c, fc2, fr2)
                ac0 += g * dc0
                ar0 += g * dr0
                ac1 += g * dc1
                ar1 += g * dr1
                ac2 += g * dc2
                ar2 += g * dr2
            c += lanes
        # d(fc)/du = W - 1 (the column axis), d(fr)/du = H - 1 (the row axis)
        return (ac0 * D(w0 - 1) + ac1 * D(w1 - 1), ar0 * D(meta[3 * l + 0, 1] - 1) + ac2 * D(w2 - 1),
                ar1 * D(meta[3 * l + 1, 1] - 1) + ar2 * D(meta[3 * l + 2, 1] - 1))

    return level_grad


@functools.lru_cache(maxsize=None)
def backward_kernel(D):
    """Kernel adding d/dfeatures (atomics into (T,C)) and d/dpoints (atomics into (N,3)),
    dim (N, L, lanes)."""
    _, inside, _, _, _ = _funcs(D)
    level_grad = _grad_funcs(D)

    @wp.kernel(enable_backward=False, module="unique", name=f"triplane_backward_{D.__name__}")
    def triplane_backward(points: wp.array2d(dtype=D), features: wp.array2d(dtype=D),
                          meta: wp.array2d(dtype=wp.int32), grad_out: wp.array2d(dtype=D), lanes: int,
                          want_features: int, want_points: int,
                          grad_features: wp.array2d(dtype=D), grad_points: wp.array2d(dtype=D)):
        n, l, c = wp.tid()
        if not inside(points[n, 0], points[n, 1], points[n, 2]):
            return
        gx, gy, gz = level_grad(points, features, meta, grad_out, n, l, c, lanes, want_features, want_points,
                                grad_features)
        if want_points != 0:
            wp.atomic_add(grad_points, n, 0, gx)
            wp.atomic_add(grad_points, n, 1, gy)
            wp.atomic_add(grad_points, n, 2, gz)

    return triplane_backward


#: threads of a block of the CUDA backward: one block per (point, level), a lane per channel
BLOCK = 32


@functools.lru_cache(maxsize=None)
def backward_block_kernel(D):
    """CUDA backward, dim (N L, BLOCK) in blocks of BLOCK: block n L + l is level l of point n,
    lane j takes channels j, j + BLOCK, ... (coalesced feature atomics); the block sums its
    lanes' d/dpoints (``wp.tile_sum``) and one lane adds it: 3 atomics per (point, level)."""
    _, inside, _, _, _ = _funcs(D)
    level_grad = _grad_funcs(D)
    V3 = wp.types.vector(length=3, dtype=D)
    lanes = BLOCK

    @wp.kernel(enable_backward=False, module="unique", name=f"triplane_backward_block_{D.__name__}")
    def triplane_backward_block(points: wp.array2d(dtype=D), features: wp.array2d(dtype=D),
                                meta: wp.array2d(dtype=wp.int32), grad_out: wp.array2d(dtype=D),
                                want_features: int, want_points: int,
                                grad_features: wp.array2d(dtype=D), grad_points: wp.array2d(dtype=D)):
        b, lane = wp.tid()
        levels = meta.shape[0] // 3
        n = b // levels
        ok = inside(points[n, 0], points[n, 1], points[n, 2])
        g = V3(D(0.0), D(0.0), D(0.0))
        if ok:
            gx, gy, gz = level_grad(points, features, meta, grad_out, n, b - n * levels, lane, lanes,
                                    want_features, want_points, grad_features)
            g = V3(gx, gy, gz)
        if want_points != 0:                    # every lane of the block reaches the sum
            s = wp.tile_sum(wp.tile(g), axis=1)
            if ok and lane == 0:
                wp.atomic_add(grad_points, n, 0, s[0])
                wp.atomic_add(grad_points, n, 1, s[1])
                wp.atomic_add(grad_points, n, 2, s[2])

    return triplane_backward_block



@functools.lru_cache(maxsize=None)
def _vector_funcs(D, C: int):
    """Device functions over (C,) channel vectors V of scalar type D."""
    V = wp.types.vector(length=C, dtype=D)
    corner = _funcs(D)[4]

    @wp.func
    def bilerp(f: wp.array(dtype=V), base: int, w: int, fc: D, fr: D):
        one = D(1.0)
        return (f[base] * ((one - fc) * (one - fr)) + f[base + 1] * (fc * (one - fr))
                + f[base + w] * ((one - fc) * fr) + f[base + w + 1] * (fc * fr))

    @wp.func
    def scatter(gf: wp.array(dtype=V), base: int, w: int, fc: D, fr: D, g: V):
        """Add g times each corner's weight to the corner (plain adds: one thread per copy)."""
        one = D(1.0)
        gf[base] += g * ((one - fc) * (one - fr))
        gf[base + 1] += g * (fc * (one - fr))
        gf[base + w] += g * ((one - fc) * fr)
        gf[base + w + 1] += g * (fc * fr)

    @wp.func
    def slopes(f: wp.array(dtype=V), base: int, w: int, h: int, fc: D, fr: D):
        """Per channel, d(bilerp)/d(u_a) and d(bilerp)/d(u_b); the caller sums the planes'
        slopes along each coordinate before weighing them by the level's gradient."""
        one = D(1.0)
        f00, f01, f10, f11 = f[base], f[base + 1], f[base + w], f[base + w + 1]
        sa, sb = D(w - 1), D(h - 1)
        da = (f01 - f00) * ((one - fr) * sa) + (f11 - f10) * (fr * sa)
        db = (f10 - f00) * ((one - fc) * sb) + (f11 - f01) * (fc * sb)
        return da, db

    return V, corner, bilerp, scatter, slopes


@functools.lru_cache(maxsize=None)
def vector_forward_kernel(D, C: int):
    """CPU kernel (points (N,3), features (T,) of V, meta, start, out (N, L) of V), dim = a range
    of points from ``start``."""
    _, inside, _, _, _ = _funcs(D)
    V, corner, bilerp, _, _ = _vector_funcs(D, C)

    @wp.kernel(enable_backward=False, module="unique", name=f"triplane_forward_vector_{D.__name__}_{C}")
    def triplane_forward_vector(points: wp.array2d(dtype=D), features: wp.array(dtype=V),
                                meta: wp.array2d(dtype=wp.int32), start: int, out: wp.array2d(dtype=V)):
        n = start + wp.tid()
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        levels = meta.shape[0] // 3
        if not inside(x, y, z):
            for l in range(levels):
                out[n, l] = V()
            return
        for l in range(levels):
            b0, w0, _h0, fc0, fr0 = corner(meta, 3 * l + 0, x, y)
            b1, w1, _h1, fc1, fr1 = corner(meta, 3 * l + 1, x, z)
            b2, w2, _h2, fc2, fr2 = corner(meta, 3 * l + 2, y, z)
            acc = bilerp(features, b0, w0, fc0, fr0)
            acc += bilerp(features, b1, w1, fc1, fr1)
            acc += bilerp(features, b2, w2, fc2, fr2)
            out[n, l] = acc

    return triplane_forward_vector


@functools.lru_cache(maxsize=None)
def vector_backward_kernel(D, C: int, want_points: bool, want_features: bool):
    """CPU kernel (points, features (T,) of V, meta, grad_out (N, L) of V, start, grad_features
    (T,) of V: this range's copy, grad_points (N, 3)), dim = a range of points from ``start``."""
    _, inside, _, _, _ = _funcs(D)
    V, corner, _, scatter, slopes = _vector_funcs(D, C)
    name = f"triplane_backward_vector_{D.__name__}_{C}_{int(want_points)}{int(want_features)}"

    @wp.kernel(enable_backward=False, module="unique", name=name)
    def triplane_backward_vector(points: wp.array2d(dtype=D), features: wp.array(dtype=V),
                                 meta: wp.array2d(dtype=wp.int32), grad_out: wp.array2d(dtype=V), start: int,
                                 grad_features: wp.array(dtype=V), grad_points: wp.array2d(dtype=D)):
        n = start + wp.tid()
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        if not inside(x, y, z):
            return
        gx, gy, gz = V(), V(), V()
        for l in range(meta.shape[0] // 3):
            g = grad_out[n, l]
            b0, w0, h0, fc0, fr0 = corner(meta, 3 * l + 0, x, y)
            b1, w1, h1, fc1, fr1 = corner(meta, 3 * l + 1, x, z)
            b2, w2, h2, fc2, fr2 = corner(meta, 3 * l + 2, y, z)
            if wp.static(want_features):
                scatter(grad_features, b0, w0, fc0, fr0, g)
                scatter(grad_features, b1, w1, fc1, fr1, g)
                scatter(grad_features, b2, w2, fc2, fr2, g)
            if wp.static(want_points):
                a0, r0 = slopes(features, b0, w0, h0, fc0, fr0)      # plane xy: (x, y)
                a1, r1 = slopes(features, b1, w1, h1, fc1, fr1)      # xz: (x, z)
                a2, r2 = slopes(features, b2, w2, h2, fc2, fr2)      # yz: (y, z)
                gx += wp.cw_mul(g, a0 + a1)
                gy += wp.cw_mul(g, r0 + a2)
                gz += wp.cw_mul(g, r1 + r2)
        if wp.static(want_points):
            ones = V(D(1.0))
            grad_points[n, 0] = wp.dot(gx, ones)
            grad_points[n, 1] = wp.dot(gy, ones)
            grad_points[n, 2] = wp.dot(gz, ones)

    return triplane_backward_vector


def _vector_forward(points, features, meta, out):
    """CPU forward into ``out`` (N, L*C), the points split into ranges over host threads."""
    D, C = R.float_type(points, features), features.shape[1]
    feats = features.contiguous()
    head = [R.arr(points), R.arr_vectors(feats), R.arr(meta)]
    view = out.view(points.shape[0], meta.shape[0] // 3, C)
    R.launch_ranges(vector_forward_kernel(D, C), R.ranges(points.shape[0]),
                    lambda i, start: head + [start, R.arr_vectors(view)])


def _vector_backward(points, features, meta, grad_out, grad_points, grad_features):
    """CPU backward into the zeroed ``grad_points`` (N, 3) and ``grad_features`` (T, C), either
    None when not wanted; a range but the first adds into its own copy, summed at the end."""
    D, C = R.float_type(points, features, grad_out), features.shape[1]
    feats = features.contiguous()
    gout = grad_out.contiguous().view(points.shape[0], meta.shape[0] // 3, C)
    copy_bytes = feats.numel() * feats.element_size() if grad_features is not None else 0
    spans = R.ranges(points.shape[0], most=1 + PRIVATE_BYTES // max(1, copy_bytes))
    if grad_features is not None:               # one feature-gradient copy per range
        copies = [grad_features] + [torch.zeros_like(grad_features) for _ in spans[1:]]
    dummy_f = R.arr_vectors(feats[:1]) if grad_features is None else None
    gp = R.arr(grad_points if grad_points is not None else points[:1])
    head = [R.arr(points), R.arr_vectors(feats), R.arr(meta), R.arr_vectors(gout)]
    kernel = vector_backward_kernel(D, C, grad_points is not None, grad_features is not None)
    R.launch_ranges(kernel, spans, lambda i, start: head + [
        start, dummy_f if grad_features is None else R.arr_vectors(copies[i]), gp])
    if grad_features is not None:
        for c in copies[1:]:
            grad_features += c

def forward(points: torch.Tensor, features: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
    """(N, 3) points, (T, C) features, (P, 3) int32 meta on one device -> (N, L*C) samples."""
    D = R.float_type(points, features)
    levels, channels = meta.shape[0] // 3, features.shape[1]
    out = torch.empty(points.shape[0], levels * channels, dtype=points.dtype, device=points.device)
    if vector_path(points.device):
        _vector_forward(points, features, meta, out)
        return out
    lanes = lanes_for(channels, points.device)
    R.launch(forward_kernel(D), (points.shape[0], levels, lanes),
             [R.arr(points), R.arr(features), R.arr(meta), lanes, R.arr(out)], points.device)
    return out


def backward(points, features, meta, grad_out, want_points: bool, want_features: bool):
    """Gradients (grad_points (N,3) or None, grad_features (T,C) or None) for ``grad_out`` (N, L*C)."""
    D = R.float_type(points, features, grad_out)
    levels, channels = meta.shape[0] // 3, features.shape[1]
    grad_points = torch.zeros_like(points) if want_points else None
    grad_features = torch.zeros_like(features) if want_features else None
    if vector_path(points.device):
        _vector_backward(points, features, meta, grad_out, grad_points, grad_features)
        return grad_points, grad_features
    grads = [None if grad_features is None else R.arr(grad_features),
             None if grad_points is None else R.arr(grad_points)]
    head = [R.arr(points), R.arr(features), R.arr(meta), R.arr(grad_out)]
    flags = [int(want_features), int(want_points)]
    blocks = points.device.type == "cuda" or getattr(wp.config, "enable_cpu_blocks", False)
    if want_features and blocks:
        R.launch(backward_block_kernel(D), (points.shape[0] * levels, BLOCK), head + flags + grads, points.device,
                 block_dim=BLOCK)
    else:
        lanes = lanes_for(channels, points.device)
        R.launch(backward_kernel(D), (points.shape[0], levels, lanes), head + [lanes] + flags + grads, points.device)
    return grad_points, grad_features
