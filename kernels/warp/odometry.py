"""Dense RGB-D odometry in Warp: the normal equations in one launch (per-thread partial sums), and
the pose update from them in one single-thread launch (6x6 Cholesky solve, SO(3) exponential).

Thread t of P walks the points t, t + P, t + 2P, ... (coalesced on CUDA), accumulates its share
of H (upper triangle), b, the cost and the inlier count in registers and writes them to row t of
a (P, 29) buffer that torch sums: no atomics, the same result on every run. The residual
histogram adds its counts atomically (whole numbers, so exact in any order); the noise scales
from it are one thread per term. On the CPU the rows are split into ranges launched from host
threads (:func:`row_spans`), each range with its own histogram, summed after. The terms are those of
:mod:`plgslam.kernels.reference.odometry`.
"""

import functools

import torch
import warp as wp

from ..reference.odometry import HIST_BINS, HIST_LOG2_HI, HIST_LOG2_LO, MAD_NORMAL, NOISE_Z0, PACKED
from . import _runtime as R


@functools.lru_cache(maxsize=None)
def _terms(D):
    """wp.funcs of dtype D: ``associate`` (one point's unscaled residuals and Jacobians) and ``profile``."""
    vec6 = wp.types.vector(length=6, dtype=D)
    vec3 = wp.types.vector(length=3, dtype=D)

    @wp.func
    def associate(points: wp.array2d(dtype=D), intensity: wp.array(dtype=D), T: wp.array2d(dtype=D),
                  K: wp.array2d(dtype=D), ref_depth: wp.array2d(dtype=D), ref_normals: wp.array3d(dtype=D),
                  ref_intensity: wp.array2d(dtype=D), ref_gradient: wp.array3d(dtype=D), max_dist: D, i: int):
        """Point i -> (terms: 0 none, 1 point-to-plane, 2 both; r_g, J_g, r_p, J_p) (unscaled)."""
        h = ref_depth.shape[0]
        w = ref_depth.shape[1]
        fx = K[0, 0]
        fy = K[1, 1]
        cx = K[0, 2]
        cy = K[1, 2]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        q = vec3(T[0, 0] * px + T[0, 1] * py + T[0, 2] * pz + T[0, 3],
                 T[1, 0] * px + T[1, 1] * py + T[1, 2] * pz + T[1, 3],
                 T[2, 0] * px + T[2, 1] * py + T[2, 2] * pz + T[2, 3])
        z = q[2]
        n_terms = int(0)
        r = D(0.0)
        J = vec6()
        rp = D(0.0)
        Jp = vec6()
        if pz > D(0.0) and z > D(0.0):              # written so that NaN fails every test
            u = fx * q[0] / z + cx
            v = fy * q[1] / z + cy
            uf = wp.floor(u + D(0.5))
            vf = wp.floor(v + D(0.5))
            if uf >= D(0.0) and uf <= D(w - 1) and vf >= D(0.0) and vf <= D(h - 1):
                xi = int(uf)
                yi = int(vf)
                d = ref_depth[yi, xi]
                nrm = vec3(ref_normals[yi, xi, 0], ref_normals[yi, xi, 1], ref_normals[yi, xi, 2])
                diff = q - vec3((uf - cx) / fx * d, (vf - cy) / fy * d, d)
                if d > D(0.0) and wp.dot(nrm, nrm) > D(0.5) and wp.dot(diff, diff) < max_dist * max_dist:
                    n_terms = 1
                    r = wp.dot(nrm, diff)
                    c = wp.cross(q, nrm)
                    J = vec6(c[0], c[1], c[2], nrm[0], nrm[1], nrm[2])
                    if u >= D(0.0) and u < D(w - 1) and v >= D(0.0) and v < D(h - 1):
                        n_terms = 2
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
                        rp = s - intensity[i]
                        g = vec3(gu * fx / z, gv * fy / z, -(gu * fx * q[0] + gv * fy * q[1]) / (z * z))
                        cg = wp.cross(q, g)
                        Jp = vec6(cg[0], cg[1], cg[2], g[0], g[1], g[2])
        return n_terms, r, J, rp, Jp

    @wp.func
    def profile(pz: D, depth_noise: D):
        """The depth-noise profile s(p_z) of the reference."""
        near = wp.max(pz - D(NOISE_Z0), D(0.0))
        return D(1.0) + depth_noise * near * near

    return associate, profile


@functools.lru_cache(maxsize=None)
def reduce_kernel(D):
    """Kernel (points (N,3), intensity (N,), T (4,4), K (3,3), ref_depth (H,W), ref_normals (H,W,3),
    ref_intensity (H,W), ref_gradient (H,W,2), scales (2,), 5 scalars, P threads, start) -> partial
    (P, 29): row t sums points t, t + P, ...; dim: rows start, start + 1, ..."""
    vec6 = wp.types.vector(length=6, dtype=D)
    mat6 = wp.types.matrix(shape=(6, 6), dtype=D)
    associate, profile = _terms(D)

    @wp.func
    def accumulate(Hm: mat6, b: vec6, cost: D, J: vec6, r: D, weight: D, delta: D):
        """(H, b, cost) plus one robust scaled residual r of Jacobian J and term weight ``weight``."""
        a = wp.abs(r)
        wr = D(1.0)
        rho = D(0.5) * r * r
        if a > delta:
            wr = delta / a
            rho = delta * (a - D(0.5) * delta)
        return Hm + (weight * wr) * wp.outer(J, J), b + (weight * wr * r) * J, cost + weight * rho

    @wp.kernel(enable_backward=False, module="unique", name=f"odometry_reduce_{D.__name__}")
    def odometry_reduce(points: wp.array2d(dtype=D), intensity: wp.array(dtype=D), T: wp.array2d(dtype=D),
                        K: wp.array2d(dtype=D), ref_depth: wp.array2d(dtype=D), ref_normals: wp.array3d(dtype=D),
                        ref_intensity: wp.array2d(dtype=D), ref_gradient: wp.array3d(dtype=D),
                        scales: wp.array(dtype=D), w_geo: D, w_photo: D, huber_k: D, depth_noise: D, max_dist: D,
                        threads: int, start: int,
                        partial: wp.array2d(dtype=D)):
        t = start + wp.tid()
        Hm = mat6()
        b = vec6()
        cost = D(0.0)
        count = D(0.0)
        i = t
        while i < points.shape[0]:
            n_terms, r, J, rp, Jp = associate(points, intensity, T, K, ref_depth, ref_normals, ref_intensity,
                                              ref_gradient, max_dist, i)
            if n_terms > 0:
                count += D(1.0)
                s_geo = scales[0] * profile(points[i, 2], depth_noise)
                Hm, b, cost = accumulate(Hm, b, cost, J / s_geo, r / s_geo, w_geo, huber_k)
            if n_terms > 1:
                Hm, b, cost = accumulate(Hm, b, cost, Jp / scales[1], rp / scales[1], w_photo, huber_k)
            i += threads
        k = int(0)
        for r6 in range(6):
            for c6 in range(r6, 6):
                partial[t, k] = Hm[r6, c6]
                k += 1
        for r6 in range(6):
            partial[t, 21 + r6] = b[r6]
        partial[t, 27] = cost
        partial[t, 28] = count

    return odometry_reduce


@functools.lru_cache(maxsize=None)
def histogram_kernel(D):
    """Kernel (the inputs of :func:`reduce_kernel` less the weights and huber_k, a point stride) ->
    hist (2, HIST_BINS) counts, added atomically (whole numbers: exact in any order); dim: threads
    start, start + 1, ... of P."""
    associate, profile = _terms(D)
    lo = D(HIST_LOG2_LO)
    inv_width = D(HIST_BINS / (HIST_LOG2_HI - HIST_LOG2_LO))

    @wp.func
    def bin_of(u: D):
        a = wp.max(wp.abs(u), D(2.0 ** HIST_LOG2_LO))
        return wp.min(int((wp.log2(a) - lo) * inv_width), HIST_BINS - 1)

    @wp.kernel(enable_backward=False, module="unique", name=f"odometry_histogram_{D.__name__}")
    def odometry_histogram(points: wp.array2d(dtype=D), intensity: wp.array(dtype=D), T: wp.array2d(dtype=D),
                           K: wp.array2d(dtype=D), ref_depth: wp.array2d(dtype=D), ref_normals: wp.array3d(dtype=D),
                           ref_intensity: wp.array2d(dtype=D), ref_gradient: wp.array3d(dtype=D),
                           scales: wp.array(dtype=D), depth_noise: D, max_dist: D, threads: int, stride: int,
                           start: int, hist: wp.array2d(dtype=D)):
        i = (start + wp.tid()) * stride
        while i < points.shape[0]:
            n_terms, r, J, rp, Jp = associate(points, intensity, T, K, ref_depth, ref_normals, ref_intensity,
                                              ref_gradient, max_dist, i)
            if n_terms > 0:
                wp.atomic_add(hist, 0, bin_of(r / (scales[0] * profile(points[i, 2], depth_noise))), D(1.0))
            if n_terms > 1:
                wp.atomic_add(hist, 1, bin_of(rp / scales[1]), D(1.0))
            i += threads * stride

    return odometry_histogram


@functools.lru_cache(maxsize=None)
def noise_scales_kernel(D):
    """Kernel (hist (2, B), scales (2,) float64, floor_geo, floor_photo, min_count) -> out (2,) float64; dim 2."""
    width = wp.float64((HIST_LOG2_HI - HIST_LOG2_LO) / HIST_BINS)

    @wp.kernel(enable_backward=False, module="unique", name=f"odometry_noise_scales_{D.__name__}")
    def odometry_noise_scales(hist: wp.array2d(dtype=D), scales: wp.array(dtype=wp.float64),
                              floor_geo: wp.float64, floor_photo: wp.float64, min_count: wp.float64,
                              out: wp.array(dtype=wp.float64)):
        t = wp.tid()
        floor = floor_geo
        if t == 1:
            floor = floor_photo
        n = wp.float64(0.0)
        for j in range(HIST_BINS):
            n += wp.float64(hist[t, j])
        out[t] = scales[t]
        if n >= min_count:
            half = n / wp.float64(2.0)
            before = wp.float64(0.0)
            j = int(0)
            while j < HIST_BINS - 1 and before + wp.float64(hist[t, j]) < half:   # the bin holding the median
                before += wp.float64(hist[t, j])
                j += 1
            frac = wp.clamp((half - before) / wp.max(wp.float64(hist[t, j]), wp.float64(1.0)),
                            wp.float64(0.0), wp.float64(1.0))
            log2_median = wp.float64(HIST_LOG2_LO) + (wp.float64(j) + frac) * width
            out[t] = wp.max(scales[t] * wp.pow(wp.float64(2.0), log2_median) / wp.float64(MAD_NORMAL), floor)

    return odometry_noise_scales


def threads_for(n: int, device: torch.device) -> int:
    """Threads of one launch: enough to fill a GPU (a few points each), few on the CPU (one thread)."""
    if device.type == "cuda":
        return max(1, min(n, 16384))
    return max(1, min(n, 64))


#: a CPU range of the normal equations or the histogram covers at least this many points: handing
#: a range to a host thread costs about 0.07 ms, a point about 67 ns (2 cores: 4800 points took
#: 0.41 ms in one launch and 0.48 in two, 76800 points 5.2 ms and 2.8)
MIN_POINTS_PER_JOB = 8192


def row_spans(threads: int, points: int, device: torch.device) -> list[tuple[int, int]]:
    """(start, stop) ranges of the ``threads`` rows: one on CUDA; on the CPU one per torch thread,
    each covering at least :data:`MIN_POINTS_PER_JOB` of the ``points``."""
    if device.type != "cpu":
        return [(0, threads)]
    return R.ranges(threads, work=points, min_work=MIN_POINTS_PER_JOB)


def _launch_rows(kernel, spans: list[tuple[int, int]], args_of, device: torch.device) -> None:
    """Launch ``kernel`` over the rows of ``spans`` with ``args_of(i, start)``: on CUDA once, on
    the CPU a range per host thread."""
    if device.type != "cpu":
        R.launch(kernel, spans[0][1], args_of(0, 0), device)
        return
    R.launch_ranges(kernel, spans, args_of)


def normal_equations(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient,
                     scales, weight_geo, weight_photo, huber_k, depth_noise, max_dist) -> torch.Tensor:
    """(29,) packed sums, as :func:`plgslam.kernels.reference.odometry.odometry_normal_equations`."""
    D = R.float_type(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales)
    dev = points.device
    threads = threads_for(points.shape[0], dev)
    partial = torch.zeros(threads, PACKED, dtype=points.dtype, device=dev)
    head = [R.arr(points), R.arr(intensity), R.arr(T), R.arr(K), R.arr(ref_depth), R.arr(ref_normals),
            R.arr(ref_intensity), R.arr(ref_gradient), R.arr(scales),
            D(weight_geo), D(weight_photo), D(huber_k), D(depth_noise), D(max_dist), threads]
    _launch_rows(reduce_kernel(D), row_spans(threads, points.shape[0], dev),
                 lambda i, start: head + [start, R.arr(partial)], dev)
    return partial.sum(0)


def residual_histogram(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient,
                       scales, depth_noise, max_dist, stride) -> torch.Tensor:
    """(2, HIST_BINS) counts, as :func:`plgslam.kernels.reference.odometry.odometry_residual_histogram`."""
    D = R.float_type(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales)
    dev = points.device
    counted = -(-points.shape[0] // stride)
    threads = threads_for(counted, dev)
    spans = row_spans(threads, counted, dev)
    hist = torch.zeros(len(spans), 2, HIST_BINS, dtype=points.dtype, device=dev)    # a copy per CPU range
    head = [R.arr(points), R.arr(intensity), R.arr(T), R.arr(K), R.arr(ref_depth), R.arr(ref_normals),
            R.arr(ref_intensity), R.arr(ref_gradient), R.arr(scales), D(depth_noise), D(max_dist), threads,
            int(stride)]
    _launch_rows(histogram_kernel(D), spans, lambda i, start: head + [start, R.arr(hist[i])], dev)
    return hist[0] if len(spans) == 1 else hist.sum(0)


def noise_scales(hist, scales, floor_geo, floor_photo, min_count) -> torch.Tensor:
    """(2,) float64, as :func:`plgslam.kernels.reference.odometry.odometry_noise_scales`."""
    D = R.float_type(hist)
    dev = hist.device
    out = torch.empty(2, dtype=torch.float64, device=dev)
    h, s = hist.contiguous(), scales.contiguous()      # float64 (the op checks it); alive until the launch is queued
    R.launch(noise_scales_kernel(D), 2, [R.arr(h), R.arr(s), wp.float64(floor_geo), wp.float64(floor_photo),
                                         wp.float64(min_count), R.arr(out)], dev)
    return out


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
