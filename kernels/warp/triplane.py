"""Multi-level tri-plane bilinear sampling in Warp: every level and plane in one launch.

Layout and conventions are those of :mod:`plgslam.kernels.layout` and the torch reference
(:mod:`plgslam.kernels.reference.triplane`): plane p of level l is rows
``meta[3l+p, 0] + r * W + c`` of the channel-last buffer ``features`` (T, C), the cell of a
lattice coordinate s = u (n - 1) is ``i0 = clamp(floor(s), 0, n - 2)`` with ``frac = s - i0``,
and a point with any coordinate outside [0, 1] gives zero features and zero gradients.

Threads: one per (point, level, lane); lane j handles channels j, j + lanes, j + 2 lanes, ...
so neighbouring threads read neighbouring channels (coalesced on CUDA). ``lanes = C`` is a
thread per point-channel; ``lanes = 1`` (the CPU default, where Warp runs one thread) loops
over the channels of a point and level and reuses its cell arithmetic.
"""

import functools
import os

import torch
import warp as wp

from . import _runtime as R


#: threads per (point, level) on CUDA, capped at C; tunable (env PLGSLAM_WARP_LANES[_BACKWARD]).
#: Fewer backward lanes mean fewer atomics into grad_points (3 per thread). 4 was the fastest, or
#: within 6 % of 8, in every column of benchmarks/warp_lanes.py on an H200
#: (results/cuda-h200-warp-lanes.json): at 2000 x 40 the backward to the points took 0.26 ms
#: against 1.89 ms with 32 lanes.
CUDA_LANES = {"forward": int(os.environ.get("PLGSLAM_WARP_LANES", "4")),
              "backward": int(os.environ.get("PLGSLAM_WARP_LANES_BACKWARD", os.environ.get("PLGSLAM_WARP_LANES", "4")))}


def lanes_for(channels: int, device: torch.device, direction: str) -> int:
    """Threads per (point, level): 1 on CPU (Warp runs one CPU thread), else CUDA_LANES capped at C."""
    if device.type != "cuda":
        return 1
    return max(1, min(channels, CUDA_LANES[direction]))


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
    def plane_cell(meta: wp.array2d(dtype=wp.int32), p: int, ua: D, ub: D):
        """Row of the lower-left texel, the plane width and the two fractions of a point."""
        h = meta[p, 1]
        w = meta[p, 2]
        c0, fc = cell(ua * D(w - 1), w)
        r0, fr = cell(ub * D(h - 1), h)
        return meta[p, 0] + r0 * w + c0, w, fc, fr

    @wp.func
    def bilerp(f: wp.array2d(dtype=D), base: int, w: int, c: int, fc: D, fr: D):
        one = D(1.0)
        return (f[base, c] * (one - fc) * (one - fr) + f[base + 1, c] * fc * (one - fr)
                + f[base + w, c] * (one - fc) * fr + f[base + w + 1, c] * fc * fr)

    return cell, inside, plane_cell, bilerp


@functools.lru_cache(maxsize=None)
def forward_kernel(D):
    """Kernel (points (N,3), features (T,C), meta (P,3) int32, lanes, out (N, L*C)), dim (N, L, lanes)."""
    _, inside, plane_cell, bilerp = _funcs(D)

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
def backward_kernel(D):
    """Kernel adding d/dfeatures (atomics into (T,C)) and d/dpoints (atomics into (N,3))."""
    _, inside, plane_cell, _ = _funcs(D)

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

    @wp.kernel(enable_backward=False, module="unique", name=f"triplane_backward_{D.__name__}")
    def triplane_backward(points: wp.array2d(dtype=D), features: wp.array2d(dtype=D),
                          meta: wp.array2d(dtype=wp.int32), grad_out: wp.array2d(dtype=D), lanes: int,
                          want_features: int, want_points: int,
                          grad_features: wp.array2d(dtype=D), grad_points: wp.array2d(dtype=D)):
        n, l, c = wp.tid()
        C = features.shape[1]
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        if not inside(x, y, z):
            return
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
        if want_points != 0:
            # d(fc)/du = W - 1 (the column axis), d(fr)/du = H - 1 (the row axis)
            wp.atomic_add(grad_points, n, 0, ac0 * D(w0 - 1) + ac1 * D(w1 - 1))
            wp.atomic_add(grad_points, n, 1, ar0 * D(meta[3 * l + 0, 1] - 1) + ac2 * D(w2 - 1))
            wp.atomic_add(grad_points, n, 2, ar1 * D(meta[3 * l + 1, 1] - 1) + ar2 * D(meta[3 * l + 2, 1] - 1))

    return triplane_backward


def forward(points: torch.Tensor, features: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
    """(N, 3) points, (T, C) features, (P, 3) int32 meta on one device -> (N, L*C) samples."""
    D = R.float_type(points, features)
    levels, channels = meta.shape[0] // 3, features.shape[1]
    out = torch.empty(points.shape[0], levels * channels, dtype=points.dtype, device=points.device)
    lanes = lanes_for(channels, points.device, "forward")
    R.launch(forward_kernel(D), (points.shape[0], levels, lanes),
             [R.arr(points), R.arr(features), R.arr(meta), lanes, R.arr(out)], points.device)
    return out


def backward(points, features, meta, grad_out, want_points: bool, want_features: bool):
    """Gradients (grad_points (N,3) or None, grad_features (T,C) or None) for ``grad_out`` (N, L*C)."""
    D = R.float_type(points, features, grad_out)
    levels, channels = meta.shape[0] // 3, features.shape[1]
    grad_points = torch.zeros_like(points) if want_points else None
    grad_features = torch.zeros_like(features) if want_features else None
    lanes = lanes_for(channels, points.device, "backward")
    R.launch(backward_kernel(D), (points.shape[0], levels, lanes),
             [R.arr(points), R.arr(features), R.arr(meta), R.arr(grad_out), lanes,
              int(want_features), int(want_points),
              None if grad_features is None else R.arr(grad_features),
              None if grad_points is None else R.arr(grad_points)], points.device)
    return grad_points, grad_features
