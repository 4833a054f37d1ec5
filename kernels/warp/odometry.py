"""Dense RGB-D odometry in Warp: the normal equations in one launch (per-thread partial sums), and
the pose update from them in one single-thread launch (6x6 Cholesky solve, SO(3) exponential).

Thread t of P walks the points t, t + P, t + 2P, ... (coalesced on CUDA), accumulates its share
of H (upper triangle), b, the cost, the inlier counts and the scale statistics in registers and
writes them to row t of a (P, 32) buffer that torch sums: no atomics, the same result on every
run. The terms are those of :mod:`plgslam.kernels.reference.odometry`.
"""

import functools

import torch
import warp as wp

from ..reference.odometry import NOISE_Z0, PACKED
from . import _runtime as R


@functools.lru_cache(maxsize=None)
def reduce_kernel(D):
    """Kernel (points (N,3), intensity (N,), T (4,4), K (3,3), ref_depth (H,W), ref_normals (H,W,3),
    ref_intensity (H,W), ref_gradient (H,W,2), scales (2,), 5 scalars, n threads) -> partial (P, 32); dim P."""
    vec6 = wp.types.vector(length=6, dtype=D)
    mat6 = wp.types.matrix(shape=(6, 6), dtype=D)
    vec3 = wp.types.vector(length=3, dtype=D)

    @wp.func
    def huber_weight(r: D, delta: D):
        a = wp.abs(r)
        if a <= delta:
            return D(1.0), D(0.5) * r * r
        return delta / a, delta * (a - D(0.5) * delta)

    @wp.func
    def accumulate(Hm: mat6, b: vec6, cost: D, J: vec6, r: D, weight: D, delta: D):
        """(H, b, cost) plus one robust scaled residual r of Jacobian J and term weight ``weight``."""
        wr, rho = huber_weight(r, delta)
        return Hm + (weight * wr) * wp.outer(J, J), b + (weight * wr * r) * J, cost + weight * rho

    @wp.func
    def clipped_square(u: D, k: D):
        return wp.min(u * u, k * k)

    @wp.kernel(enable_backward=False, module="unique", name=f"odometry_reduce_{D.__name__}")
    def odometry_reduce(points: wp.array2d(dtype=D), intensity: wp.array(dtype=D), T: wp.array2d(dtype=D),
                        K: wp.array2d(dtype=D), ref_depth: wp.array2d(dtype=D), ref_normals: wp.array3d(dtype=D),
                        ref_intensity: wp.array2d(dtype=D), ref_gradient: wp.array3d(dtype=D),
                        scales: wp.array(dtype=D), w_geo: D, w_photo: D, huber_k: D, depth_noise: D, max_dist: D,
                        threads: int,
                        partial: wp.array2d(dtype=D)):
        t = wp.tid()
        n_pts = points.shape[0]
        h = ref_depth.shape[0]
        w = ref_depth.shape[1]
        fx = K[0, 0]
        fy = K[1, 1]
        cx = K[0, 2]
        cy = K[1, 2]
        Hm = mat6()
        b = vec6()
        cost = D(0.0)
        count = D(0.0)
        clip_g = D(0.0)
        clip_p = D(0.0)
        count_p = D(0.0)
        s_photo = scales[1]
        i = t
        while i < n_pts:
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            q = vec3(T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3],
                     T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3],
                     T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3])
            i += threads
            z = q[2]
            if not (pz > D(0.0) and z > D(0.0)):      # written so that NaN fails every test
                continue
            u = fx * q[0] / z + cx
            v = fy * q[1] / z + cy
            uf = wp.floor(u + D(0.5))
            vf = wp.floor(v + D(0.5))
            if not (uf >= D(0.0) and uf <= D(w - 1) and vf >= D(0.0) and vf <= D(h - 1)):
                continue
            xi = int(uf)
            yi = int(vf)
            d = ref_depth[yi, xi]
            if not (d > D(0.0)):
                continue
            nrm = vec3(ref_normals[yi, xi, 0], ref_normals[yi, xi, 1], ref_normals[yi, xi, 2])
            if wp.dot(nrm, nrm) <= D(0.5):
                continue
            diff = q - vec3((uf - cx) / fx * d, (vf - cy) / fy * d, d)
            if not (wp.dot(diff, diff) < max_dist * max_dist):
                continue
            count += D(1.0)
            near = wp.max(pz - D(NOISE_Z0), D(0.0))
            s_geo = scales[0] * (D(1.0) + depth_noise * near * near)
            r = wp.dot(nrm, diff) / s_geo
            c = wp.cross(q, nrm) / s_geo
            J = vec6(c[0], c[1], c[2], nrm[0] / s_geo, nrm[1] / s_geo, nrm[2] / s_geo)
            Hm, b, cost = accumulate(Hm, b, cost, J, r, w_geo, huber_k)
            clip_g += clipped_square(r, huber_k)
            if not (u >= D(0.0) and u < D(w - 1) and v >= D(0.0) and v < D(h - 1)):
                continue
            u0 = wp.floor(u)
            v0 = wp.floor(v)
            a = u - u0
            e = v - v0
            x0 = int(u0)
            y0 = int(v0)
            k00 = (D(1.0) - a) * (D(1.0) - e)
            k01 = a * (D(1.0) - e)
            k10 = (D(1.0) - a) * e
            k11 = a * e
            s = (k00 * ref_intensity[y0, x0] + k01 * ref_intensity[y0, x0 + 1]
                 + k10 * ref_intensity[y0 + 1, x0] + k11 * ref_intensity[y0 + 1, x0 + 1])
            gu = (k00 * ref_gradient[y0, x0, 0] + k01 * ref_gradient[y0, x0 + 1, 0]
                  + k10 * ref_gradient[y0 + 1, x0, 0] + k11 * ref_gradient[y0 + 1, x0 + 1, 0])
            gv = (k00 * ref_gradient[y0, x0, 1] + k01 * ref_gradient[y0, x0 + 1, 1]
                  + k10 * ref_gradient[y0 + 1, x0, 1] + k11 * ref_gradient[y0 + 1, x0 + 1, 1])
            rp = (s - intensity[i - threads]) / s_photo
            g = vec3(gu * fx / z, gv * fy / z, -(gu * fx * q[0] + gv * fy * q[1]) / (z * z)) / s_photo
            cg = wp.cross(q, g)
            Jp = vec6(cg[0], cg[1], cg[2], g[0], g[1], g[2])
            Hm, b, cost = accumulate(Hm, b, cost, Jp, rp, w_photo, huber_k)
            clip_p += clipped_square(rp, huber_k)
            count_p += D(1.0)
        k = int(0)
        for r6 in range(6):
            for c6 in range(r6, 6):
                partial[t, k] = Hm[r6, c6]
                k += 1
        for r6 in range(6):
            partial[t, 21 + r6] = b[r6]
        partial[t, 27] = cost
        partial[t, 28] = count
        partial[t, 29] = clip_g
        partial[t, 30] = clip_p
        partial[t, 31] = count_p

    return odometry_reduce


def threads_for(n: int, device: torch.device) -> int:
    """Threads of one launch: enough to fill a GPU (a few points each), few on the CPU (one thread)."""
    if device.type == "cuda":
        return max(1, min(n, 16384))
    return max(1, min(n, 64))


def normal_equations(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient,
                     scales, weight_geo, weight_photo, huber_k, depth_noise, max_dist) -> torch.Tensor:
    """(32,) packed sums, as :func:`plgslam.kernels.reference.odometry.odometry_normal_equations`."""
    D = R.float_type(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales)
    dev = points.device
    threads = threads_for(points.shape[0], dev)
    partial = torch.zeros(threads, PACKED, dtype=points.dtype, device=dev)
    R.launch(reduce_kernel(D), threads,
             [R.arr(points), R.arr(intensity), R.arr(T), R.arr(K), R.arr(ref_depth), R.arr(ref_normals),
              R.arr(ref_intensity), R.arr(ref_gradient), R.arr(scales),
              D(weight_geo), D(weight_photo), D(huber_k), D(depth_noise), D(max_dist), threads, R.arr(partial)], dev)
    return partial.sum(0)


mat66d = wp.types.matrix(shape=(6, 6), dtype=wp.float64)
vec6d = wp.types.vector(length=6, dtype=wp.float64)


@wp.func
def cholesky_solve6(H: mat66d, b: vec6d, eps: wp.float64):
    """(x, ok): x = (H + eps I)^{-1} b by Cholesky; ok False where it is not positive definite."""
    L = mat66d()
    ok = True
    for j in range(6):
        s = H[j, j] + eps
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > wp.float64(0.0)):
            ok = False
            s = wp.float64(1.0)
        L[j, j] = wp.sqrt(s)
        for i in range(j + 1, 6):
            t = H[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    y = vec6d()
    for i in range(6):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * y[k]
        y[i] = t / L[i, i]
    x = vec6d()
    for ii in range(6):
        i = 5 - ii
        t = y[i]
        for k in range(i + 1, 6):
            t -= L[k, i] * x[k]
        x[i] = t / L[i, i]
    return x, ok


@wp.kernel(enable_backward=False, module="unique", name="odometry_pose_update")
def pose_update_kernel(packed: wp.array(dtype=wp.float64), T: wp.array2d(dtype=wp.float64),
                       out: wp.array2d(dtype=wp.float64)):
    """One thread: out = exp(xi) T, xi = -(H + eps I)^{-1} b (see the torch reference)."""
    H = mat66d()
    b = vec6d()
    k = int(0)
    big = wp.float64(0.0)
    for r in range(6):
        for col in range(r, 6):
            H[r, col] = packed[k]
            H[col, r] = packed[k]
            k += 1
        b[r] = packed[21 + r]
        big = wp.max(big, wp.abs(H[r, r]))
    x, ok = cholesky_solve6(H, b, wp.float64(1e-9) * big + wp.float64(1e-12))
    finite = True
    for r in range(6):
        if not wp.isfinite(x[r]):
            finite = False
    w = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    v = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    if ok and finite and packed[28] >= wp.float64(6.0):
        w = wp.vec3d(-x[0], -x[1], -x[2])
        v = wp.vec3d(-x[3], -x[4], -x[5])
    t2 = wp.dot(w, w)
    t = wp.sqrt(t2 + wp.float64(1e-24))
    a = wp.sin(t) / t
    c = (wp.float64(1.0) - wp.cos(t)) / (t2 + wp.float64(1e-24))
    if t2 < wp.float64(1e-8):
        a = wp.float64(1.0) - t2 / wp.float64(6.0)
        c = wp.float64(0.5) - t2 / wp.float64(24.0)
    K = wp.skew(w)
    R = wp.identity(n=3, dtype=wp.float64) + a * K + c * (K @ K)
    for r in range(3):
        for q in range(3):
            out[r, q] = R[r, 0] * T[0, q] + R[r, 1] * T[1, q] + R[r, 2] * T[2, q]
        out[r, 3] = R[r, 0] * T[0, 3] + R[r, 1] * T[1, 3] + R[r, 2] * T[2, 3] + v[r]
        out[3, r] = T[3, r]
    out[3, 3] = T[3, 3]


def pose_update(packed: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """(4, 4) float64, as :func:`plgslam.kernels.reference.odometry.odometry_pose_update`."""
    out = torch.empty_like(T)
    sums = packed.double().contiguous()                 # alive until the launch is queued
    R.launch(pose_update_kernel, 1, [R.arr(sums), R.arr(T), R.arr(out)], T.device)
    return out
