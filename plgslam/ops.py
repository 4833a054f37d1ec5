"""The kernel ops of plgslam, each with ``backend="auto" | "torch" | "warp" | "taichi"``.

Every op checks its inputs (shape, dtype, device, finiteness) and raises a ``ValueError`` or
``TypeError`` naming the argument, then runs the chosen backend. Inside :func:`trusted_inputs`
the checks that read tensor values (finiteness, near < far, beta > 0) are skipped: on a GPU
each is a host-device synchronisation, so the SLAM's inner loops use it and check their losses. All backends agree with the
pure-torch reference (``plgslam.kernels.reference``) within the tolerances in tests/.

Example::

    layout = PlaneLayout.from_box([2.0, 2.0, 1.0], [0.24, 0.06], channels=32)
    feats = layout.init_features().requires_grad_()
    f = triplane_sample(torch.rand(1000, 3), feats, layout)     # (1000, 64)
"""
from __future__ import annotations

import contextlib
import math
import threading

import torch

from .bindings.registry import available_backends, get_op, resolve_backend
from .kernels.layout import PLANE_AXES, PLANE_NAMES, PlaneLayout
from .kernels.reference.odometry import HIST_BINS as ODOMETRY_HISTOGRAM_BINS
from .kernels.reference.odometry import HIST_LOG2_HI as ODOMETRY_HISTOGRAM_LOG2_HI
from .kernels.reference.odometry import HIST_LOG2_LO as ODOMETRY_HISTOGRAM_LOG2_LO
from .kernels.reference.odometry import PACKED as PACKED_NORMAL_EQUATIONS
from .kernels.reference.odometry import unpack as unpack_normal_equations
from .kernels.reference.render_loss import TERMS as RENDER_LOSS_TERMS
from .kernels.reference.smoothness import random_regions
from .kernels.transfer import upload

__all__ = [
    "PlaneLayout", "PLANE_NAMES", "PLANE_AXES", "available_backends", "resolve_backend",
    "triplane_sample", "sample_along_rays", "composite", "smoothness_loss", "random_regions",
    "trusted_inputs", "upload", "odometry_normal_equations", "unpack_normal_equations",
    "odometry_pose_update", "odometry_residual_histogram", "odometry_noise_scales", "ODOMETRY_HISTOGRAM_BINS",
    "ODOMETRY_HISTOGRAM_LOG2_LO", "ODOMETRY_HISTOGRAM_LOG2_HI", "render_loss", "RENDER_LOSS_TERMS",
]
_FLOATS = (torch.float32, torch.float64)
_local = threading.local()


@contextlib.contextmanager
def trusted_inputs(enabled: bool = True):
    """Within this block (in this thread) the ops skip the checks that read tensor values;
    shape, dtype and device checks stay. For loops whose inputs the caller vouches for."""
    before = getattr(_local, "trusted", False)
    _local.trusted = enabled
    try:
        yield
    finally:
        _local.trusted = before


def _check_values() -> bool:
    return not getattr(_local, "trusted", False)


def _check_tensor(name: str, x, ndim: int | None = None, dtypes=_FLOATS, finite: bool = True):
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if dtypes is not None and x.dtype not in dtypes:
        raise TypeError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {x.dtype}")
    if ndim is not None and x.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(x.shape)}")
    if finite and x.numel() and _check_values() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def _check_same(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor, dtype: bool = True):
    if x.device != ref.device:
        raise ValueError(f"{name} is on {x.device} but {ref_name} is on {ref.device}; put both on one device")
    if dtype and x.dtype != ref.dtype:
        raise TypeError(f"{name} has dtype {x.dtype} but {ref_name} has {ref.dtype}; use one dtype")


def _check_layout(layout, features: torch.Tensor):
    if not isinstance(layout, PlaneLayout):
        raise TypeError(f"layout must be a plgslam.ops.PlaneLayout, got {type(layout).__name__}")
    want = (layout.num_texels, layout.channels)
    if tuple(features.shape) != want:
        raise ValueError(f"features must have shape (num_texels, channels) = {want} for this layout, "
                         f"got {tuple(features.shape)}")


def triplane_sample(points: torch.Tensor, features: torch.Tensor, layout: PlaneLayout,
                    backend: str = "auto") -> torch.Tensor:
    """Bilinear samples of every level and all three planes, summed per level, levels concatenated.

    Args:
        points: (N, 3) float32/float64, coordinates normalised to the box: [0, 1]^3 inside.
        features: (T, C) same dtype and device, the packed planes (see :class:`PlaneLayout`).
        layout: resolutions of the levels; C = ``layout.channels``.
        backend: "auto", "torch", "warp" or "taichi".
    Returns:
        (N, L*C) features. Points outside [0, 1]^3 get exactly zero features and zero
        gradients (mask them in the caller with ``((points >= 0) & (points <= 1)).all(-1)``).
        Differentiable w.r.t. ``features`` and ``points``.

    .. math:: f(u) = \\Vert_l \\sum_{ab} \\mathrm{bilerp}(P_{l,ab}, u_a (n_a - 1), u_b (n_b - 1))
    """
    _check_tensor("points", points, ndim=2)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    _check_tensor("features", features, ndim=2, finite=False)
    _check_same("features", features, "points", points)
    _check_layout(layout, features)
    return get_op("triplane_sample", backend, points.device)(points, features, layout)


def _as_per_ray(name: str, v, ref: torch.Tensor) -> torch.Tensor:
    if isinstance(v, (int, float)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
        return torch.full_like(ref, float(v))
    _check_tensor(name, v)
    _check_same(name, v, "depth", ref)
    if v.shape != ref.shape:
        raise ValueError(f"{name} must be a number or have shape {tuple(ref.shape)} like depth, got {tuple(v.shape)}")
    return v


def sample_along_rays(depth: torch.Tensor, near, far, n_stratified: int = 32, n_surface: int = 8,
                      band: float = 0.06, seed: int = 0, jitter: bool = True,
                      backend: str = "auto") -> torch.Tensor:
    """Sorted sample depths per ray: stratified on [near, far] plus samples near the depth.

    Args:
        depth: (R,) observed depth in metres; 0 (or negative) marks a missing depth, whose
            ray then gets all its samples stratified on [near, far].
        near, far: numbers or (R,) tensors with 0 <= near < far.
        n_stratified, n_surface: samples per ray (K_s >= 1, K_d >= 0).
        band: the surface samples lie in [depth - band, depth + band] clipped to [near, far].
        seed: jitter seed; the same seed gives the same samples on every backend and device.
        jitter: False puts every sample at the middle of its stratum.
    Returns:
        (R, K_s + K_d) depths, sorted along the last axis, no gradient.
    """
    _check_tensor("depth", depth, ndim=1)
    if isinstance(n_stratified, bool) or not isinstance(n_stratified, int) or n_stratified < 1:
        raise ValueError(f"n_stratified must be an int >= 1, got {n_stratified!r}")
    if isinstance(n_surface, bool) or not isinstance(n_surface, int) or n_surface < 0:
        raise ValueError(f"n_surface must be an int >= 0, got {n_surface!r}")
    if not (isinstance(band, (int, float)) and math.isfinite(band) and band >= 0):
        raise ValueError(f"band must be a finite number >= 0, got {band!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    near_t = _as_per_ray("near", near, depth)
    far_t = _as_per_ray("far", far, depth)
    if depth.numel() and _check_values() and not bool(((near_t >= 0) & (far_t > near_t)).all()):
        raise ValueError("near and far must satisfy 0 <= near < far on every ray")
    fn = get_op("sample_along_rays", backend, depth.device)
    with torch.no_grad():
        return fn(depth.detach(), near_t.detach(), far_t.detach(), n_stratified, n_surface,
                  float(band), seed, bool(jitter))


def _composite_inputs(sdf, rgb, z, beta) -> torch.Tensor:
    """Check the inputs of :func:`composite`; returns beta as a () tensor."""
    _check_tensor("sdf", sdf, ndim=2)
    _check_tensor("rgb", rgb, ndim=3)
    _check_tensor("z", z, ndim=2)
    _check_same("rgb", rgb, "sdf", sdf)
    _check_same("z", z, "sdf", sdf)
    if tuple(rgb.shape) != (*sdf.shape, 3):
        raise ValueError(f"rgb must have shape (R, K, 3) = {(*sdf.shape, 3)}, got {tuple(rgb.shape)}")
    if z.shape != sdf.shape:
        raise ValueError(f"z must have the shape of sdf {tuple(sdf.shape)}, got {tuple(z.shape)}")
    if isinstance(beta, (int, float)):
        beta = torch.tensor(float(beta), dtype=sdf.dtype, device=sdf.device)
    _check_tensor("beta", beta)
    _check_same("beta", beta, "sdf", sdf)
    if beta.numel() != 1:
        raise ValueError(f"beta must be a single value, got shape {tuple(beta.shape)}")
    beta = beta.reshape(())
    if _check_values() and not bool(beta > 0):
        raise ValueError(f"beta must be > 0, got {float(beta)}")
    return beta


def composite(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, beta,
              return_weights: bool = False, backend: str = "auto"):
    """Volume-render depth and colour from SDF samples (PLGSLAM eq. 4-5).

    Args:
        sdf: (R, K) SDF in truncation units; rgb: (R, K, 3); z: (R, K) sample depths
            (sorted along K; no gradient flows to z).
        beta: () tensor or number > 0, the sharpness; sigma = sigmoid(-sdf/beta)/beta.
        return_weights: also return the (R, K) weights w_k.
    Returns:
        depth (R,), color (R, 3)[, weights (R, K)]; differentiable w.r.t. sdf, rgb, beta.

    .. math:: w_k = e^{-\\sum_{m<k}\\sigma_m}(1 - e^{-\\sigma_k}),\\ \\hat d = \\sum_k w_k z_k
    """
    beta = _composite_inputs(sdf, rgb, z, beta)
    depth, color, weights = get_op("composite", backend, sdf.device)(sdf, rgb, z, beta)
    return (depth, color, weights) if return_weights else (depth, color)


def render_loss(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, beta, color: torch.Tensor,
                depth: torch.Tensor, mask: torch.Tensor, truncation: float, weights, backend: str = "auto"):
    """Compositing and the rendering loss terms in one op (one kernel per direction).

    Args:
        sdf, rgb, z, beta: as in :func:`composite`.
        color: (R, 3) and depth: (R,) the observations (depth 0: missing); mask: (R,) bool, the
            rays whose terms count; truncation: the SDF band (m, > 0).
        weights: 5 numbers or a (5,) tensor, the weights of :data:`RENDER_LOSS_TERMS` (colour,
            depth, free space, SDF centre, SDF tail).
    Returns:
        loss (), parts (5,) the unweighted terms (no gradient), depth (R,), color (R, 3); loss,
        depth and color differentiable w.r.t. sdf, rgb and beta.

    .. math:: L = \\sum_i w_i L_i \\text{ (the terms: plgslam.kernels.reference.render_loss)}
    """
    beta = _composite_inputs(sdf, rgb, z, beta)
    _check_tensor("color", color, ndim=2)
    _check_tensor("depth", depth, ndim=1)
    _check_same("color", color, "sdf", sdf)
    _check_same("depth", depth, "sdf", sdf)
    if tuple(color.shape) != (sdf.shape[0], 3) or depth.shape != sdf.shape[:1]:
        raise ValueError(f"color and depth must have shapes {(sdf.shape[0], 3)} and {(sdf.shape[0],)} (R = rays of sdf), "
                         f"got {tuple(color.shape)} and {tuple(depth.shape)}")
    _check_tensor("mask", mask, ndim=1, dtypes=(torch.bool,), finite=False)
    _check_same("mask", mask, "sdf", sdf, dtype=False)
    if mask.shape != depth.shape:
        raise ValueError(f"mask must have shape {tuple(depth.shape)}, got {tuple(mask.shape)}")
    if not (isinstance(truncation, (int, float)) and math.isfinite(truncation) and truncation > 0):
        raise ValueError(f"truncation must be a number > 0, got {truncation!r}")
    weights = torch.as_tensor(weights, dtype=sdf.dtype, device=sdf.device) if not isinstance(weights, torch.Tensor) \
        else weights.to(dtype=sdf.dtype, device=sdf.device)
    if weights.shape != (len(RENDER_LOSS_TERMS),):
        raise ValueError(f"weights must hold {len(RENDER_LOSS_TERMS)} values {RENDER_LOSS_TERMS}, got shape {tuple(weights.shape)}")
    return get_op("render_loss", backend, sdf.device)(sdf, rgb, z, beta, color, depth, mask, float(truncation), weights)


def smoothness_loss(features: torch.Tensor, layout: PlaneLayout, regions: torch.Tensor,
                    backend: str = "auto") -> torch.Tensor:
    """Mean squared difference between neighbouring texels over a region of each plane.

    Args:
        features: (T, C) packed planes of ``layout``.
        regions: (P, 4) int64 rows [r0, c0, h, w], one per plane (P = 3 * levels): rows
            r0..r0+h-1 and columns c0..c0+w-1, with r0 + h <= H - 1 and c0 + w <= W - 1 so
            every texel has its lower and right neighbour; h = 0 or w = 0 skips the plane.
            :func:`random_regions` draws them.
    Returns:
        () the loss; differentiable w.r.t. ``features``.
    """
    _check_tensor("features", features, ndim=2)
    _check_layout(layout, features)
    _check_tensor("regions", regions, ndim=2, dtypes=(torch.int64, torch.int32))
    if tuple(regions.shape) != (layout.num_planes, 4):
        raise ValueError(f"regions must have shape (num_planes, 4) = {(layout.num_planes, 4)}, "
                         f"got {tuple(regions.shape)}")
    regions = regions.detach().to("cpu", torch.int64)
    r0, c0, h, w = regions.unbind(-1)
    shapes = torch.tensor(layout.plane_shapes, dtype=torch.int64)
    used = (h > 0) & (w > 0)
    bad = (r0 < 0) | (c0 < 0) | (h < 0) | (w < 0) | (used & ((r0 + h > shapes[:, 0] - 1) | (c0 + w > shapes[:, 1] - 1)))
    if bool(bad.any()):
        p = int(bad.nonzero()[0, 0])
        raise ValueError(f"regions[{p}] = {regions[p].tolist()} does not fit plane {p} of shape "
                         f"{layout.plane_shapes[p]} (need r0 + h <= H - 1 and c0 + w <= W - 1)")
    return get_op("smoothness_loss", backend, features.device)(features, layout, regions)


def _check_image(name: str, x, ref: torch.Tensor, shape: tuple):
    _check_tensor(name, x, finite=False)
    _check_same(name, x, "points", ref)
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")


def _check_odometry_inputs(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales,
                           **numbers) -> None:
    """The checks shared by the odometry ops (``numbers``: finite, >= 0; huber_k > 0)."""
    _check_tensor("points", points, ndim=2)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    _check_image("intensity", intensity, points, (points.shape[0],))
    _check_image("T", T, points, (4, 4))
    _check_image("K", K, points, (3, 3))
    _check_image("scales", scales, points, (2,))
    if _check_values() and not bool(((scales > 0) & torch.isfinite(scales)).all()):
        raise ValueError(f"scales must be finite and > 0, got {scales.tolist()}")
    _check_tensor("ref_depth", ref_depth, ndim=2, finite=False)
    h, w = ref_depth.shape
    _check_image("ref_depth", ref_depth, points, (h, w))
    _check_image("ref_normals", ref_normals, points, (h, w, 3))
    _check_image("ref_intensity", ref_intensity, points, (h, w))
    _check_image("ref_gradient", ref_gradient, points, (h, w, 2))
    for name, v in numbers.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) or (name == "huber_k" and v == 0):
            raise ValueError(f"{name} must be a finite number >= 0 (> 0 for huber_k), got {v!r}")


def odometry_normal_equations(points: torch.Tensor, intensity: torch.Tensor, T: torch.Tensor, K: torch.Tensor,
                              ref_depth: torch.Tensor, ref_normals: torch.Tensor, ref_intensity: torch.Tensor,
                              ref_gradient: torch.Tensor, scales: torch.Tensor, weight_geo: float = 1.0,
                              weight_photo: float = 1.0, huber_k: float = 1.345, depth_noise: float = 0.0,
                              max_dist: float = 0.1, backend: str = "auto", packed: bool = False):
    """The Gauss-Newton normal equations of dense RGB-D odometry (projective ICP + photometric),
    reduced over all points in one launch. Not differentiable (a solver step, not a loss).

    Args:
        points: (N, 3) current-frame points in its camera coordinates (those at z <= 0, e.g. pixels
            without depth, are skipped); intensity: (N,) theirs.
        T: (4, 4) guess of T_ref_cur (current camera -> reference camera).
        K: (3, 3) intrinsics of the reference images.
        ref_depth: (H, W) metres, 0 where missing; ref_normals: (H, W, 3) unit normals in the
            reference camera (0 where missing); ref_intensity: (H, W); ref_gradient: (H, W, 2)
            d intensity / d u (column) and / d v (row) per pixel.
        scales: (2,) noise scales of the point-to-plane (m, at near range) and intensity
            residuals, which divide them (on the points' device; read there, never synchronised).
        weight_geo, weight_photo: weights of the two terms; huber_k: the Huber threshold in
            units of the scales; depth_noise: beta of the depth-noise profile
            s(z) = 1 + beta max(z - 0.4, 0)^2 that also divides the point-to-plane residual
            (0: the same noise at every depth); max_dist (m): association distance.
        packed: return the (29,) sums as they are (H's upper triangle, b, cost, count; see
            :func:`unpack_normal_equations`), the input of :func:`odometry_pose_update`.
    Returns:
        H (6, 6), b (6,), cost (), count () on the device, for the left update
        T <- exp(xi) T with xi = [rotation, translation]: the step is xi = -H^{-1} b.

    .. math:: H = \\sum \\lambda w J_u J_u^T,\\ b = \\sum \\lambda w J_u u,\\
              u_g = n \\cdot (T p - v) / (\\sigma_g s(p_z)),\\ u_p = (I_{ref}(\\pi(T p)) - I) / \\sigma_p
    """
    _check_odometry_inputs(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales,
                           weight_geo=weight_geo, weight_photo=weight_photo, huber_k=huber_k,
                           depth_noise=depth_noise, max_dist=max_dist)
    fn = get_op("odometry_normal_equations", backend, points.device)
    with torch.no_grad():
        sums = fn(points.detach(), intensity.detach(), T.detach(), K.detach(), ref_depth.detach(),
                  ref_normals.detach(), ref_intensity.detach(), ref_gradient.detach(), scales.detach(),
                  float(weight_geo), float(weight_photo), float(huber_k), float(depth_noise), float(max_dist))
    return sums if packed else unpack_normal_equations(sums)


def odometry_residual_histogram(points: torch.Tensor, intensity: torch.Tensor, T: torch.Tensor, K: torch.Tensor,
                                ref_depth: torch.Tensor, ref_normals: torch.Tensor, ref_intensity: torch.Tensor,
                                ref_gradient: torch.Tensor, scales: torch.Tensor, depth_noise: float = 0.0,
                                max_dist: float = 0.1, stride: int = 1, backend: str = "auto") -> torch.Tensor:
    """Counts of the scaled residuals |u| of :func:`odometry_normal_equations` (same association,
    same arguments) in log-spaced bins, in one launch: the statistics of a median scale estimate
    (:func:`odometry_noise_scales`). Not differentiable. ``stride``: count only the points
    0, stride, 2 stride, ... (a median needs far fewer points than a frame has).

    Returns:
        (2, ODOMETRY_HISTOGRAM_BINS) of the points' dtype on their device: row 0 the point-to-plane
        term, row 1 the photometric one; bin j counts 2^(lo + j w) <= |u| < 2^(lo + (j + 1) w) with
        lo, hi = ODOMETRY_HISTOGRAM_LOG2_LO, _HI and w = (hi - lo) / bins; the first bin also
        holds the smaller |u|, the last the larger.
    """
    _check_odometry_inputs(points, intensity, T, K, ref_depth, ref_normals, ref_intensity, ref_gradient, scales,
                           depth_noise=depth_noise, max_dist=max_dist)
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    fn = get_op("odometry_residual_histogram", backend, points.device)
    with torch.no_grad():
        return fn(points.detach(), intensity.detach(), T.detach(), K.detach(), ref_depth.detach(),
                  ref_normals.detach(), ref_intensity.detach(), ref_gradient.detach(), scales.detach(),
                  float(depth_noise), float(max_dist), stride)


def odometry_noise_scales(hist: torch.Tensor, scales: torch.Tensor, floor: tuple = (1e-6, 1e-6),
                          min_count: int = 16, backend: str = "auto") -> torch.Tensor:
    """The noise scales of the two odometry residuals from their histogram (one launch, on the
    device, no host synchronisation): per term sigma median(|u|) / 0.6745, the median absolute
    deviation of a normal residual, interpolated log-linearly inside its bin.

    Args:
        hist: (2, ODOMETRY_HISTOGRAM_BINS) counts of :func:`odometry_residual_histogram`, made
            at ``scales`` (2,) (float64, same device).
        floor: the smallest scales (point-to-plane, photometric), > 0.
        min_count: a term with fewer counted points keeps its scale.
    Returns:
        (2,) float64.
    """
    _check_tensor("hist", hist, ndim=2)
    if tuple(hist.shape) != (2, ODOMETRY_HISTOGRAM_BINS):
        raise ValueError(f"hist must have shape (2, {ODOMETRY_HISTOGRAM_BINS}), got {tuple(hist.shape)}")
    _check_tensor("scales", scales, ndim=1, dtypes=(torch.float64,))
    if tuple(scales.shape) != (2,):
        raise ValueError(f"scales must have shape (2,), got {tuple(scales.shape)}")
    _check_same("scales", scales, "hist", hist, dtype=False)
    if len(floor) != 2 or not all(isinstance(f, (int, float)) and math.isfinite(f) and f > 0 for f in floor):
        raise ValueError(f"floor must be two finite numbers > 0, got {floor!r}")
    if not (isinstance(min_count, int) and min_count >= 1):
        raise ValueError(f"min_count must be an int >= 1, got {min_count!r}")
    fn = get_op("odometry_noise_scales", backend, hist.device)
    with torch.no_grad():
        return fn(hist.detach(), scales.detach(), float(floor[0]), float(floor[1]), int(min_count))


def odometry_pose_update(packed: torch.Tensor, T: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """One Gauss-Newton update of T_ref_cur from the sums of :func:`odometry_normal_equations`,
    on their device without a host synchronisation. Not differentiable.

    Args:
        packed: (29,) the normal equations' sums (float32 or float64); T: (4, 4) float64 pose.
    Returns:
        (4, 4) float64 exp(xi) T, xi = -(H + eps I)^{-1} b (eps: a 1e-9 relative damping); T
        unchanged where fewer than 6 points are associated or the step is not finite.
    """
    _check_tensor("packed", packed, ndim=1)
    if packed.shape[0] != PACKED_NORMAL_EQUATIONS:
        raise ValueError(f"packed must have shape ({PACKED_NORMAL_EQUATIONS},), got {tuple(packed.shape)}")
    _check_tensor("T", T, ndim=2, dtypes=(torch.float64,))
    if tuple(T.shape) != (4, 4):
        raise ValueError(f"T must have shape (4, 4), got {tuple(T.shape)}")
    _check_same("T", T, "packed", packed, dtype=False)
    fn = get_op("odometry_pose_update", backend, T.device)
    with torch.no_grad():
        return fn(packed.detach(), T.detach().contiguous())
