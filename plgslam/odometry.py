"""Dense RGB-D odometry: image pyramids and coarse-to-fine Gauss-Newton on the odometry op.

A frame becomes a :class:`Pyramid` (per level: depth, normals from depth, intensity and its
gradients, intrinsics, and the valid pixels as camera-frame points); :func:`align` estimates
T_ref_cur, the current camera in the reference camera, from a guess by Gauss-Newton steps on
:func:`plgslam.ops.odometry_normal_equations` (projective point-to-plane ICP plus a photometric
term), coarsest level first. The steps run on the frames' device without a host synchronisation
(a fixed number per level, each two launches, :func:`plgslam.ops.odometry_normal_equations` and
:func:`plgslam.ops.odometry_pose_update`, and two for the noise scales before it,
:func:`plgslam.ops.odometry_residual_histogram` and
:func:`plgslam.ops.odometry_noise_scales`); one read-back at the end gives the pose and the
finest level's statistics.

The two residuals are weighed by their noise: each is divided by its scale, the point-to-plane
one also by a depth-noise profile that grows with the square of the range (the noise model of
Kinect-type depth). The scales are estimated from the residuals at the current pose, before
every Gauss-Newton step: their median absolute value over 0.6745, which
outliers up to half of the points do not move (:func:`plgslam.ops.odometry_residual_histogram`, then
:func:`plgslam.ops.odometry_noise_scales`), and at least ``noise_floor``, the sensor's precision
(noise-free depth, whose residuals are mostly zero, would otherwise weigh every other point down
to nothing). So a blurred or badly exposed sequence leans on its geometry, a flat but textured
one on its intensity, and a frame far from its guess starts with scales wide enough to converge,
with no weight set by hand. Each level's scales are carried from frame to frame (``scales`` of
:func:`align_device`) to centre the histogram's bins.

Example::

    ref, cur = Pyramid.build(rgb0, depth0, K), Pyramid.build(rgb1, depth1, K)
    res = align(cur, ref, torch.eye(4))          # res.T: T_ref_cur (4, 4); res.degenerate
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from . import ops
from .geometry import so3_exp
from .ops import unpack_normal_equations


@dataclass(frozen=True)
class OdometryParams:
    """Settings of :func:`align` (the tracker fills them from TrackingConfig)."""
    iters: tuple = (10, 6, 4)          #: Gauss-Newton steps per level, coarsest first
    weight_geo: float = 1.0            #: weight of the point-to-plane term (of its scaled residual)
    weight_photo: float = 1.0          #: weight of the photometric term (of its scaled residual)
    huber_k: float = 1.345             #: Huber threshold, in units of the estimated noise scales
    depth_noise: float = 1.58          #: beta of the depth-noise profile 1 + beta max(z - 0.4 m, 0)^2 (0: flat)
    noise_floor: tuple = (0.0005, 0.0039)  #: smallest scales at the finest level (m, intensity), halved per level
    max_dist: float = 0.07             #: association distance (m)
    min_eig_ratio: float = 1e-4        #: smaller lambda_min / lambda_max of the finest H: degenerate
    backend: str = "auto"


@dataclass
class Level:
    """One pyramid level of an RGB-D frame (H, W at this level)."""
    depth: torch.Tensor          #: (H, W) metres, 0 where missing
    normals: torch.Tensor        #: (H, W, 3) unit normals in camera coordinates, 0 where missing
    intensity: torch.Tensor      #: (H, W) grey in [0, 1]
    gradient: torch.Tensor       #: (H, W, 2) d intensity / d u, d v (per pixel)
    K: torch.Tensor              #: (3, 3) intrinsics at this level
    points: torch.Tensor         #: (H*W, 3) camera-frame points of the pixels (the origin where depth is missing)
    point_intensity: torch.Tensor  #: (H*W,) their intensity


def grey(rgb: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) colour in [0, 1] -> (H, W) luminance."""
    return rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114


def half_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """(3, 3) intrinsics of an image downsampled 2x (pixel centres kept)."""
    out = K.clone()
    out[0, 0], out[1, 1] = K[0, 0] / 2, K[1, 1] / 2
    out[0, 2], out[1, 2] = (K[0, 2] + 0.5) / 2 - 0.5, (K[1, 2] + 0.5) / 2 - 0.5
    return out


def half_depth(depth: torch.Tensor, rel: float = 0.05) -> torch.Tensor:
    """(H, W) -> (H/2, W/2): the mean of each 2x2 block's valid depths that lie within
    ``rel`` (relative) of the block's nearest; 0 where none is valid."""
    h, w = depth.shape[0] // 2 * 2, depth.shape[1] // 2 * 2
    blocks = depth[:h, :w].reshape(h // 2, 2, w // 2, 2).permute(0, 2, 1, 3).reshape(h // 2, w // 2, 4)
    valid = blocks > 0
    near = torch.where(valid, blocks, torch.full_like(blocks, float("inf"))).min(-1, keepdim=True).values
    keep = valid & (blocks <= near * (1 + rel))
    n = keep.sum(-1)
    return torch.where(n > 0, (blocks * keep).sum(-1) / n.clamp_min(1), torch.zeros_like(blocks[..., 0]))


def half_image(img: torch.Tensor) -> torch.Tensor:
    """(H, W) -> (H/2, W/2) 2x2 block means."""
    return F.avg_pool2d(img[None, None], 2)[0, 0]


def vertex_map(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(H, W) depth -> (H, W, 3) camera-frame points (zero depth gives the origin)."""
    h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, device=depth.device, dtype=depth.dtype),
                          torch.arange(w, device=depth.device, dtype=depth.dtype), indexing="ij")
    return torch.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)


def normals_from_depth(depth: torch.Tensor, K: torch.Tensor, max_jump: float = 0.05) -> torch.Tensor:
    """(H, W, 3) unit normals (facing the camera) from central differences of the vertex map;
    0 at the border, where a neighbour is missing or a neighbour's depth differs by more than
    ``max_jump`` (relative)."""
    V = vertex_map(depth, K)
    out = torch.zeros_like(V)
    c = depth[1:-1, 1:-1]
    nb = [depth[1:-1, 2:], depth[1:-1, :-2], depth[2:, 1:-1], depth[:-2, 1:-1]]
    ok = (c > 0)
    for d in nb:
        ok = ok & (d > 0) & ((d - c).abs() <= max_jump * c)
    du = V[1:-1, 2:] - V[1:-1, :-2]
    dv = V[2:, 1:-1] - V[:-2, 1:-1]
    n = torch.cross(du, dv, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where((n * V[1:-1, 1:-1]).sum(-1, keepdim=True) > 0, -n, n)    # face the camera
    out[1:-1, 1:-1] = n * ok[..., None]
    return out


@functools.lru_cache(maxsize=None)
def sobel(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(2, 1, 3, 3) Sobel kernels along u and v, divided by 8 (cached: made once per device, never
    inside a CUDA-graph capture, which forbids copies from the host)."""
    kx = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], dtype=dtype) / 8
    return torch.stack([kx, kx.T])[:, None].to(device)


def image_gradient(img: torch.Tensor) -> torch.Tensor:
    """(H, W) -> (H, W, 2) Sobel derivatives along u and v (per pixel); 0 at the border."""
    g = F.conv2d(img[None, None], sobel(img.device, img.dtype))[0]     # (2, H-2, W-2)
    return F.pad(g, (1, 1, 1, 1)).permute(1, 2, 0).contiguous()


def make_level(intensity: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> Level:
    """A :class:`Level` from (H, W) intensity and depth and (3, 3) intrinsics."""
    normals = normals_from_depth(depth, K)
    points = vertex_map(depth, K).reshape(-1, 3).contiguous()       # the op skips the missing ones (z = 0)
    return Level(depth.contiguous(), normals, intensity.contiguous(), image_gradient(intensity), K.contiguous(),
                 points, intensity.reshape(-1).contiguous())


class Pyramid:
    """Levels of an RGB-D frame, finest first (each half the size of the one before)."""

    def __init__(self, levels: list[Level]):
        self.levels = levels

    @classmethod
    def build(cls, rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, n_levels: int = 3,
              max_depth: float | None = None) -> "Pyramid":
        """rgb (H, W, 3) in [0, 1] (or (H, W) intensity), depth (H, W) metres, K (3, 3).
        Depth beyond ``max_depth`` counts as missing."""
        dtype = depth.dtype if depth.dtype in (torch.float32, torch.float64) else torch.float32
        I = (grey(rgb) if rgb.dim() == 3 else rgb).to(dtype)
        D = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth)).to(dtype)
        if max_depth is not None:
            D = torch.where(D > max_depth, torch.zeros_like(D), D)
        K = K.to(dtype=dtype, device=depth.device)
        levels = [make_level(I, D, K)]
        for _ in range(n_levels - 1):
            I, D, K = half_image(I), half_depth(D), half_intrinsics(K)
            levels.append(make_level(I, D, K))
        return cls(levels)

    def clone(self) -> "Pyramid":
        """A copy with its own tensors."""
        return Pyramid([Level(*[getattr(lv, f.name).clone() for f in fields(Level)]) for lv in self.levels])


@dataclass
class OdometryResult:
    T: torch.Tensor              #: (4, 4) estimated T_ref_cur (float64, on the host)
    cost: float                  #: cost at the finest level's last step, per inlier
    inliers: int                 #: associated points at the finest level
    inlier_fraction: float       #: of the finest level's points with depth
    eig_ratio: float             #: lambda_min / lambda_max of the finest level's H
    degenerate: bool             #: eig_ratio below OdometryParams.min_eig_ratio, too few inliers, or not finite


def update(T: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """The left update exp(xi) T with xi = [omega, upsilon]: R' = exp(omega) R, t' = exp(omega) t + upsilon."""
    Rw = so3_exp(xi[:3])
    out = T.clone()
    out[:3, :3] = Rw @ T[:3, :3]
    out[:3, 3] = Rw @ T[:3, 3] + xi[3:]
    return out


def _op_args(cur: Level, ref: Level, T: torch.Tensor, scales: torch.Tensor) -> tuple:
    """The tensors of the odometry ops for ``cur`` against ``ref`` at T_ref_cur ``T`` with noise ``scales`` (2,)."""
    Td = T.to(device=cur.points.device, dtype=cur.points.dtype)
    return (cur.points, cur.point_intensity, Td, ref.K, ref.depth, ref.normals, ref.intensity, ref.gradient,
            scales.to(cur.points.dtype))


def normal_equations(cur: Level, ref: Level, T: torch.Tensor, p: OdometryParams, scales: torch.Tensor) -> torch.Tensor:
    """(29,) packed sums of the op for ``cur`` against ``ref`` at T_ref_cur ``T`` with noise ``scales`` (2,)."""
    return ops.odometry_normal_equations(*_op_args(cur, ref, T, scales), p.weight_geo, p.weight_photo, p.huber_k,
                                         p.depth_noise, p.max_dist, backend=p.backend, packed=True)


#: the residual histogram counts about this many of a level's pixels at the most (a stride over
#: them): the median's relative standard error is then about 1 %
HIST_POINTS = 16384


def residual_histogram(cur: Level, ref: Level, T: torch.Tensor, p: OdometryParams, scales: torch.Tensor) -> torch.Tensor:
    """(2, bins) counts of the scaled residuals |u| of at most about HIST_POINTS pixels (see
    :func:`plgslam.ops.odometry_residual_histogram`)."""
    stride = -(-cur.points.shape[0] // HIST_POINTS)
    return ops.odometry_residual_histogram(*_op_args(cur, ref, T, scales), p.depth_noise, p.max_dist,
                                           stride=stride, backend=p.backend)


def initial_scales(n_levels: int, device=None) -> torch.Tensor:
    """(n_levels, 2) float64 noise scales to start :func:`align_device` from: 2 mm point-to-plane
    at near range, 0.02 intensity (the first histogram re-estimates them)."""
    return torch.tensor([[0.002, 0.02]] * n_levels, dtype=torch.float64, device=device)


def align_device(cur: Pyramid, ref: Pyramid, T0: torch.Tensor, params: OdometryParams = OdometryParams(),
                 scales: torch.Tensor | None = None) -> torch.Tensor:
    """The steps of :func:`align` without a host synchronisation (CUDA-graph safe): (46,) float64 on
    the frames' device, T_ref_cur (16, row-major), the finest level's 29 packed sums at it
    (:func:`plgslam.ops.unpack_normal_equations`) and the number of its pixels with depth.

    ``scales`` ((levels, 2) float64 on the frames' device, :func:`initial_scales`): each level's
    noise scales, re-estimated in place before every step (pass the same tensor frame after
    frame to carry them); None starts from :func:`initial_scales`."""
    fine = cur.levels[0]
    T = T0.detach().to(device=fine.points.device, dtype=torch.float64)
    n = len(params.iters)
    if scales is None:
        scales = initial_scales(n, fine.points.device)
    with ops.trusted_inputs():                   # the pyramids are finite by construction; T is checked after
        for lvl in reversed(range(n)):
            c, r = cur.levels[lvl], ref.levels[lvl]
            floor = tuple(f / 2 ** lvl for f in params.noise_floor)   # 2x2 averaging halves the noise
            for _ in range(params.iters[n - 1 - lvl]):
                hist = residual_histogram(c, r, T, params, scales[lvl])
                scales[lvl].copy_(ops.odometry_noise_scales(hist, scales[lvl], floor, backend=params.backend))
                T = ops.odometry_pose_update(normal_equations(c, r, T, params, scales[lvl]), T, backend=params.backend)
        sums = normal_equations(fine, ref.levels[0], T, params, scales[0])
    return torch.cat([T.reshape(-1), sums.double(), (fine.depth > 0).sum().double()[None]])


def read_result(packed: torch.Tensor, params: OdometryParams = OdometryParams()) -> OdometryResult:
    """The :class:`OdometryResult` of :func:`align_device`'s (46,) output (one read-back)."""
    host = packed.cpu()
    finite = bool(torch.isfinite(host).all())
    T, (H, _, cost, inliers), with_depth = host[:16].reshape(4, 4), unpack_normal_equations(host[16:45]), host[45]
    cost, inliers, with_depth = float(cost), int(inliers), float(with_depth)
    eig = torch.linalg.eigvalsh(H) if finite else torch.zeros(6, dtype=torch.float64)
    ratio = float(eig[0] / eig[-1]) if float(eig[-1]) > 0 else 0.0
    return OdometryResult(T, cost / max(inliers, 1), inliers, inliers / max(with_depth, 1), ratio,
                          not finite or ratio < params.min_eig_ratio or inliers < 6)


def align(cur: Pyramid, ref: Pyramid, T0: torch.Tensor, params: OdometryParams = OdometryParams(),
          scales: torch.Tensor | None = None) -> OdometryResult:
    """T_ref_cur by coarse-to-fine Gauss-Newton from the guess ``T0`` (4, 4) (``scales``: see
    :func:`align_device`).

    Both pyramids need at least ``len(params.iters)`` levels. The result's eigenvalue ratio and
    inlier counts come from the normal equations at the final pose of the finest level."""
    return read_result(align_device(cur, ref, T0, params, scales), params)
