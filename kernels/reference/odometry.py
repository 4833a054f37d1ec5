"""Dense RGB-D odometry normal equations (projective ICP + photometric), pure torch.

Each current-frame point p_i (camera coordinates, intensity I_i) is moved into the reference
camera by the guess T = T_ref_cur, q_i = R p_i + t, and projected with the reference intrinsics.
The nearest reference pixel gives the vertex v (its depth back-projected) and normal n; the
photometric term reads the reference intensity J and its pixel gradients bilinearly at the
projection. With the left update T <- exp(xi) T, xi = [omega, upsilon], dq = omega x q + upsilon:

.. math::
    r_g = n \\cdot (q - v), \\quad J_g = [q \\times n, n] \\\\
    r_p = J(\\pi(q)) - I_i, \\quad J_p = [q \\times g, g], \\quad
    g = \\nabla J^T \\frac{\\partial \\pi}{\\partial q} \\\\
    u_g = r_g / (\\sigma_g s(p_z)), \\quad u_p = r_p / \\sigma_p, \\quad
    s(z) = 1 + \\beta \\max(z - z_0, 0)^2 \\\\
    H = \\sum \\lambda w(u) J_u J_u^T, \\quad b = \\sum \\lambda w(u) J_u u, \\quad
    c = \\sum \\lambda \\rho(u)

with J_u = J / (sigma s) the Jacobian of the scaled residual, Huber weights
w(u) = min(1, k / |u|) and Huber cost rho. The residuals are divided by their noise scales
sigma (``scales``), the geometric one also by the depth-noise profile s of the current point's
depth (Kinect-type sensors: noise growing with the square of the range from z_0 = 0.4 m); the
Huber threshold k is in units of the scales. A second op counts the scaled residuals |u| of each
term into log-spaced bins (:func:`odometry_residual_histogram`), a third turns the counts into
the scales' median (MAD) estimate (:func:`odometry_noise_scales`). A point is associated when
p_z > 0 (one at z <= 0, e.g. a pixel without depth, is skipped), q_z > 0, its nearest pixel
lies in the image with depth > 0 and a unit normal, and |q - v| < max_dist; its photometric term also needs the four bilinear neighbours in the image.
"""
from __future__ import annotations

import torch

#: layout of the packed per-launch sums: 21 upper-triangular entries of H, 6 of b, cost, count
#: (geometric inliers)
TRIU = torch.triu_indices(6, 6)
PACKED = 21 + 6 + 2
NOISE_Z0 = 0.4       #: depth (m) from which the depth-noise profile grows
#: bins of :func:`odometry_residual_histogram`: HIST_BINS per term, uniform in log2 |u| over
#: [HIST_LOG2_LO, HIST_LOG2_HI]; smaller |u| count into the first bin, larger into the last
HIST_BINS = 48
HIST_LOG2_LO, HIST_LOG2_HI = -6.0, 6.0


def noise_profile(z: torch.Tensor, depth_noise: float) -> torch.Tensor:
    """s(z) = 1 + depth_noise * max(z - NOISE_Z0, 0)^2: the geometric noise at depth z relative to near range."""
    return 1 + depth_noise * (z - NOISE_Z0).clamp_min(0) ** 2


def huber(r: torch.Tensor, delta: float):
    """(weight w(r), cost rho(r)) of the Huber loss of threshold ``delta``."""
    a = r.abs()
    inside = a <= delta
    w = torch.where(inside, torch.ones_like(r), delta / a.clamp_min(1e-30))
    rho = torch.where(inside, 0.5 * r * r, delta * (a - 0.5 * delta))
    return w, rho


def unpack(packed: torch.Tensor):
    """(29,) packed sums -> H (6, 6), b (6,), cost (), count () (the geometric inliers)."""
    H = packed.new_zeros(6, 6)
    H[TRIU[0], TRIU[1]] = packed[:21]
    H = H + H.triu(1).T
    return H, packed[21:27], packed[27], packed[28]


def _bilinear(img: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """img (H, W, C) at float pixel (u, v) (both (N,), all in bounds) -> (N, C)."""
    u0, v0 = u.floor(), v.floor()
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    x0, y0 = u0.long(), v0.long()
    return ((1 - a) * (1 - b) * img[y0, x0] + a * (1 - b) * img[y0, x0 + 1]
            + (1 - a) * b * img[y0 + 1, x0] + a * b * img[y0 + 1, x0 + 1])


def terms(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, max_dist):
    """Per-point residuals and Jacobians.

    Returns (r_g (N,), J_g (N, 6), valid_g (N,) bool, r_p (N,), J_p (N, 6), valid_p (N,) bool);
    invalid entries are zero."""
    h, w = ref_depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    q = points @ T[:3, :3].T + T[:3, 3]
    z = q[:, 2]
    zs = torch.where(z > 0, z, torch.ones_like(z))
    u, v = fx * q[:, 0] / zs + cx, fy * q[:, 1] / zs + cy
    ui, vi = torch.floor(u + 0.5), torch.floor(v + 0.5)
    inside = (points[:, 2] > 0) & (z > 0) & (ui >= 0) & (ui <= w - 1) & (vi >= 0) & (vi <= h - 1)
    xi = torch.where(inside, ui, torch.zeros_like(ui)).long()
    yi = torch.where(inside, vi, torch.zeros_like(vi)).long()
    d = ref_depth[yi, xi]
    n = ref_normals[yi, xi]
    vert = torch.stack([(xi.to(d.dtype) - cx) / fx * d, (yi.to(d.dtype) - cy) / fy * d, d], -1)
    diff = q - vert
    valid_g = inside & (d > 0) & ((n * n).sum(-1) > 0.5) & ((diff * diff).sum(-1) < max_dist * max_dist)
    r_g = torch.where(valid_g, (n * diff).sum(-1), torch.zeros_like(z))
    J_g = torch.cat([torch.cross(q, n, dim=-1), n], -1) * valid_g[:, None]

    valid_p = valid_g & (u >= 0) & (u < w - 1) & (v >= 0) & (v < h - 1)
    us = torch.where(valid_p, u, torch.zeros_like(u))
    vs = torch.where(valid_p, v, torch.zeros_like(v))
    img = torch.cat([ref_intensity[..., None], ref_gradient], -1)
    s = _bilinear(img, us, vs)
    r_p = torch.where(valid_p, s[:, 0] - intensity, torch.zeros_like(z))
    gu, gv = s[:, 1], s[:, 2]
    g = torch.stack([gu * fx / zs, gv * fy / zs, -(gu * fx * q[:, 0] + gv * fy * q[:, 1]) / (zs * zs)], -1)
    J_p = torch.cat([torch.cross(q, g, dim=-1), g], -1) * valid_p[:, None]
    return r_g, J_g, valid_g, r_p, J_p, valid_p


def scaled_terms(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales,
                 depth_noise: float, max_dist: float):
    """:func:`terms` divided by the noise: (u_g, J_g, valid_g, u_p, J_p, valid_p), u = r / sigma."""
    r_g, J_g, valid_g, r_p, J_p, valid_p = terms(points, intensity, T, K, ref_depth, ref_normals,
                                                 ref_intensity, ref_gradient, max_dist)
    sg = scales[0] * noise_profile(points[:, 2], depth_noise)
    return r_g / sg, J_g / sg[:, None], valid_g, r_p / scales[1], J_p / scales[1], valid_p


def histogram_bin(u: torch.Tensor) -> torch.Tensor:
    """(N,) int64 bin of each |u| (see :data:`HIST_BINS`)."""
    width = (HIST_LOG2_HI - HIST_LOG2_LO) / HIST_BINS
    t = (torch.log2(u.abs().clamp_min(2.0 ** HIST_LOG2_LO)) - HIST_LOG2_LO) / width
    return t.floor().clamp(0, HIST_BINS - 1).long()


def odometry_residual_histogram(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient,
                                scales, depth_noise: float, max_dist: float, stride: int = 1) -> torch.Tensor:
    """Counts of the associated points' scaled residuals |u| (arguments as
    :func:`odometry_normal_equations`), of every ``stride``-th point (0, stride, 2 stride, ...).

    Returns:
        (2, HIST_BINS) of the points' dtype: row 0 the point-to-plane term, row 1 the
        photometric one; bin j holds 2^(lo + j w) <= |u| < 2^(lo + (j + 1) w),
        w = (HIST_LOG2_HI - HIST_LOG2_LO) / HIST_BINS (the first and last bins open-ended).
    """
    u_g, _, valid_g, u_p, _, valid_p = scaled_terms(points[::stride], intensity[::stride], T, K, ref_depth,
                                                   ref_normals, ref_intensity, ref_gradient, scales, depth_noise,
                                                   max_dist)
    out = points.new_zeros(2, HIST_BINS)
    for row, (u, valid) in enumerate(((u_g, valid_g), (u_p, valid_p))):
        out[row].index_add_(0, histogram_bin(u), valid.to(points.dtype))
    return out


#: the median of |u| for a standard normal u: MAD / MAD_NORMAL estimates the standard deviation
MAD_NORMAL = 0.6744897501960817


def odometry_noise_scales(hist: torch.Tensor, scales: torch.Tensor, floor_geo: float, floor_photo: float,
                          min_count: int) -> torch.Tensor:
    """Noise scales from the residual histogram: per term sigma median(|u|) / MAD_NORMAL.

    Args:
        hist: (2, HIST_BINS) counts of :func:`odometry_residual_histogram`, made at ``scales``.
        scales: (2,) float64 sigma_g, sigma_p; floor_geo, floor_photo: the smallest results.
        min_count: a term with fewer points keeps its scale.
    Returns:
        (2,) float64; the median is interpolated log-linearly inside its bin (the first bin
        that holds half of the points)."""
    bins = hist.shape[1]
    width = (HIST_LOG2_HI - HIST_LOG2_LO) / bins
    h = hist.to(scales.dtype)
    cum = h.cumsum(1)
    n = cum[:, -1]
    half = n[:, None] / 2
    j = (cum < half).sum(1, keepdim=True).clamp(max=bins - 1)
    before = torch.where(j > 0, cum.gather(1, (j - 1).clamp_min(0)), torch.zeros_like(half))
    frac = ((half - before) / h.gather(1, j).clamp_min(1)).clamp(0, 1)
    log2_median = HIST_LOG2_LO + (j.to(scales.dtype) + frac) * width
    new = scales * torch.exp2(log2_median[:, 0]) / MAD_NORMAL
    new = torch.stack([new[0].clamp_min(floor_geo), new[1].clamp_min(floor_photo)])
    return torch.where(n >= min_count, new, scales)


def odometry_normal_equations(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient,
                              scales, weight_geo: float, weight_photo: float, huber_k: float, depth_noise: float,
                              max_dist: float) -> torch.Tensor:
    """Args:
        points: (N, 3) current-frame points (camera coordinates); intensity: (N,) their intensity.
        T: (4, 4) guess of T_ref_cur; K: (3, 3) reference intrinsics.
        ref_depth: (H, W) metres (0: missing); ref_normals: (H, W, 3) unit normals in reference
            camera coordinates (0: missing); ref_intensity: (H, W); ref_gradient: (H, W, 2) its
            derivatives along u (columns) and v (rows) per pixel.
        scales: (2,) noise scales sigma_g (m, at near range), sigma_p of the two residuals.
        weight_geo, weight_photo: lambda of the two terms; huber_k: k, in units of the scales;
        depth_noise: beta of the depth-noise profile (0: the same noise at every depth);
        max_dist: association distance (m).
    Returns:
        (29,) packed sums: H's upper triangle (row-major), b, cost, inlier count (see
        :data:`PACKED`, :func:`unpack`).
    """
    u_g, J_g, valid_g, u_p, J_p, valid_p = scaled_terms(points, intensity, T, K, ref_depth, ref_normals,
                                                        ref_intensity, ref_gradient, scales, depth_noise, max_dist)
    wg, rho_g = huber(u_g, huber_k)
    wp, rho_p = huber(u_p, huber_k)
    wg = weight_geo * wg * valid_g
    wp = weight_photo * wp * valid_p
    H = (J_g * wg[:, None]).T @ J_g + (J_p * wp[:, None]).T @ J_p
    b = (J_g * (wg * u_g)[:, None]).sum(0) + (J_p * (wp * u_p)[:, None]).sum(0)
    cost = weight_geo * (rho_g * valid_g).sum() + weight_photo * (rho_p * valid_p).sum()
    return torch.cat([H[TRIU[0], TRIU[1]], b, cost[None], valid_g.sum().to(points.dtype)[None]])


def _so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(3,) axis-angle -> (3, 3) rotation (Rodrigues, series near 0)."""
    t2 = (w * w).sum()
    t = torch.sqrt(t2 + 1e-24)
    small = t2 < 1e-8
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    c = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / (t2 + 1e-24))
    k = torch.zeros(3, 3, dtype=w.dtype, device=w.device)
    k[0, 1], k[0, 2], k[1, 2] = -w[2], w[1], -w[0]
    k = k - k.T
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * k + c * (k @ k)


def odometry_pose_update(packed: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """One Gauss-Newton update of a pose from its normal equations, in float64.

    Args:
        packed: (29,) sums of :func:`odometry_normal_equations`; T: (4, 4) float64 T_ref_cur.
    Returns:
        (4, 4) float64 exp(xi) T with xi = [omega, upsilon] = -(H + eps I)^{-1} b (Cholesky;
        eps = 1e-9 max|diag H| + 1e-12), so R' = exp(omega) R, t' = exp(omega) t + upsilon.
        T itself where fewer than 6 points are associated, H + eps I is not positive definite
        or the step is not finite.
    """
    H, b, _, count = unpack(packed.double())
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    L, info = torch.linalg.cholesky_ex(H + eye * (1e-9 * H.diagonal().abs().amax() + 1e-12))
    x = torch.cholesky_solve(b[:, None], L)[:, 0]
    ok = (count >= 6) & (info == 0) & torch.isfinite(x).all()
    xi = torch.where(ok, -x, torch.zeros_like(x))
    R = _so3_exp(xi[:3])
    out = T.clone()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ T[:3, 3] + xi[3:]
    return out
