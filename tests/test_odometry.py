"""Dense RGB-D odometry: the op's reference against finite differences, the kernels against the
reference, and coarse-to-fine alignment on synthetic frames."""
import math

import numpy as np
import pytest
import torch
from _common import DEVICES, backend_device_params, seeded

from plgslam import ops
from plgslam.datasets.synthetic import SyntheticScene
from plgslam.geometry import rotation_angle
from plgslam.kernels.reference import odometry as ref
from plgslam.odometry import (OdometryParams, Pyramid, align, half_intrinsics, initial_scales, normals_from_depth,
                              grey as to_grey,
                              update, vertex_map)

PARAMS = backend_device_params("odometry_normal_equations")
HIST_PARAMS = backend_device_params("odometry_residual_histogram")
SCALE_PARAMS = backend_device_params("odometry_noise_scales")
H, W, FX = 24, 32, 30.0


def make_inputs(n=600, dtype=torch.float64, seed=0, device="cpu", linear=False):
    """Random reference images and points that mostly project into them near the depth.
    ``linear``: the intensity a u + b v + c with its exact gradient (a, b) (else both random)."""
    g = seeded(seed)
    K = torch.tensor([[FX, 0, (W - 1) / 2], [0, FX, (H - 1) / 2], [0, 0, 1]], dtype=dtype)
    depth = 1.5 + 0.3 * torch.rand(H, W, generator=g, dtype=dtype)
    depth[torch.rand(H, W, generator=g) < 0.1] = 0
    normals = torch.nn.functional.normalize(torch.randn(H, W, 3, generator=g, dtype=dtype), dim=-1)
    normals[torch.rand(H, W, generator=g) < 0.05] = 0
    intensity = torch.rand(H, W, generator=g, dtype=dtype)
    gradient = torch.randn(H, W, 2, generator=g, dtype=dtype)
    if linear:
        gradient[:] = gradient.new_tensor([0.013, -0.021])
        vv, uu = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
        intensity = 0.4 + 0.013 * uu - 0.021 * vv
    u = torch.rand(n, generator=g, dtype=dtype) * (W + 4) - 2          # some project outside
    v = torch.rand(n, generator=g, dtype=dtype) * (H + 4) - 2
    z = 1.5 + 0.3 * torch.rand(n, generator=g, dtype=dtype)
    points = torch.stack([(u - K[0, 2]) / FX * z, (v - K[1, 2]) / FX * z, z], -1)
    T = update(torch.eye(4, dtype=torch.float64), 0.02 * torch.randn(6, generator=g, dtype=torch.float64)).to(dtype)
    scales = torch.tensor([0.004, 0.05], dtype=dtype) * (1 + torch.rand(2, generator=g, dtype=dtype))
    out = (points, torch.rand(n, generator=g, dtype=dtype), T, K, depth, normals, intensity, gradient, scales)
    return tuple(x.to(device) for x in out)


KW = dict(weight_geo=1.0, weight_photo=0.3, huber_k=1.5, depth_noise=1.58, max_dist=0.25)


def _pixel(points, T, K):
    """(N,) flat index of each point's nearest reference pixel (for detecting association switches)."""
    q = points @ T[:3, :3].T + T[:3, 3]
    u, v = (K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2] + 0.5).floor(), (K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2] + 0.5).floor()
    return v * 10 * W + u


def test_reference_jacobians_match_finite_differences():
    args = make_inputs(n=200, linear=True)
    points, T, K = args[0], args[2], args[3]
    base = ref.terms(*args[:8], max_dist=KW["max_dist"])
    eps = 1e-6
    for k in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[k] = eps
        Tp, Tm = update(T, xi), update(T, -xi)
        plus = ref.terms(points, args[1], Tp, *args[3:8], max_dist=KW["max_dist"])
        minus = ref.terms(points, args[1], Tm, *args[3:8], max_dist=KW["max_dist"])
        same_pixel = (_pixel(points, Tp, K) == _pixel(points, T, K)) & (_pixel(points, Tm, K) == _pixel(points, T, K))
        for r in (0, 3):                           # point-to-plane, photometric
            keep = base[r + 2] & plus[r + 2] & minus[r + 2] & same_pixel
            assert keep.sum() > 50
            fd = (plus[r] - minus[r]) / (2 * eps)
            torch.testing.assert_close(fd[keep], base[r + 1][keep, k], atol=1e-5, rtol=1e-5)


def test_reference_normal_equations_are_the_weighted_sums():
    args = make_inputs(n=300)
    packed = ref.odometry_normal_equations(*args, **KW)
    H, b, cost, count = ref.unpack(packed)
    r_g, J_g, v_g, r_p, J_p, v_p = ref.terms(*args[:8], max_dist=KW["max_dist"])
    z, (s_g, s_p), k = args[0][:, 2], args[8], KW["huber_k"]
    H_loop, b_loop = torch.zeros(6, 6, dtype=H.dtype), torch.zeros(6, dtype=H.dtype)
    for i in range(len(r_g)):                  # one point at a time, from the formulas of the docstring
        sigma = s_g * (1 + KW["depth_noise"] * max(float(z[i]) - 0.4, 0.0) ** 2)
        for valid, r, J, lam, sc in ((v_g, r_g, J_g, KW["weight_geo"], sigma), (v_p, r_p, J_p, KW["weight_photo"], s_p)):
            if valid[i]:
                u, Ju = r[i] / sc, J[i] / sc
                w = lam * min(1.0, k / abs(float(u)))
                H_loop += w * torch.outer(Ju, Ju)
                b_loop += w * Ju * u
    torch.testing.assert_close(H, H_loop)
    torch.testing.assert_close(b, b_loop)
    torch.testing.assert_close(H, H.T)
    assert int(count) == int(v_g.sum()) and 0 < int(count) < 300 and float(cost) > 0
    assert packed.shape == (29,)


def test_reference_histogram_counts_each_scaled_residual_once():
    args = make_inputs(n=300)
    hist = ref.odometry_residual_histogram(*args, depth_noise=KW["depth_noise"], max_dist=KW["max_dist"])
    r_g, _, v_g, r_p, _, v_p = ref.terms(*args[:8], max_dist=KW["max_dist"])
    z, (s_g, s_p) = args[0][:, 2], args[8]
    want = torch.zeros(2, ref.HIST_BINS, dtype=hist.dtype)
    width = (ref.HIST_LOG2_HI - ref.HIST_LOG2_LO) / ref.HIST_BINS
    for i in range(len(r_g)):                  # one point at a time: j = floor((log2 |u| - lo) / w), clamped
        sigma = s_g * (1 + KW["depth_noise"] * max(float(z[i]) - 0.4, 0.0) ** 2)
        for row, (valid, u) in enumerate(((v_g, r_g[i] / sigma), (v_p, r_p[i] / s_p))):
            if valid[i]:
                j = math.floor((math.log2(max(abs(float(u)), 2.0 ** ref.HIST_LOG2_LO)) - ref.HIST_LOG2_LO) / width)
                want[row, min(max(j, 0), ref.HIST_BINS - 1)] += 1
    torch.testing.assert_close(hist, want, rtol=0, atol=0)
    assert hist[0].sum() == v_g.sum() and hist[1].sum() == v_p.sum() > 0
    every_third = ref.odometry_residual_histogram(*args, depth_noise=KW["depth_noise"], max_dist=KW["max_dist"],
                                                  stride=3)
    assert every_third[0].sum() == v_g[::3].sum() and every_third[1].sum() == v_p[::3].sum()

def _estimate(r: torch.Tensor, start: float, backend: str = "torch", device: str = "cpu") -> float:
    """One :func:`ops.odometry_noise_scales` of residuals r (both terms alike), binned at the scale ``start``."""
    j = ref.histogram_bin(r / start)
    row = torch.zeros(ref.HIST_BINS, dtype=torch.float64).index_add_(0, j, torch.ones_like(r))
    est = ops.odometry_noise_scales(torch.stack([row, row]).to(device),
                                    torch.tensor([start, start], dtype=torch.float64, device=device), backend=backend)
    assert float(est[0]) == float(est[1])
    return float(est[0])


@pytest.mark.parametrize("backend, device", SCALE_PARAMS)
@pytest.mark.parametrize("sigma, start", [(0.01, 0.002), (0.01, 0.05), (0.3, 1.0), (0.3, 0.3)])
def test_noise_scales_are_the_mad_of_the_residuals(backend, device, sigma, start):
    """From any binning scale, one estimate on normal residuals is their standard deviation and
    equals the exact MAD / 0.6745; outliers (10 % here, 50 sigma away) move it by the MAD's +13 %."""
    r = sigma * torch.randn(20000, generator=seeded(7), dtype=torch.float64)
    clean = r[2000:]
    assert abs(_estimate(clean, start, backend, device) / float(clean.abs().median() / 0.6745) - 1) < 0.005
    assert abs(_estimate(clean, start, backend, device) / sigma - 1) < 0.02
    r[:2000] = 50 * sigma
    assert 0.08 < _estimate(r, start, backend, device) / sigma - 1 < 0.18


@pytest.mark.parametrize("backend, device", SCALE_PARAMS)
def test_noise_scales_keep_a_scale_without_points_and_respect_the_floor(backend, device):
    est = torch.tensor([0.01, 0.05], dtype=torch.float64, device=device)
    hist = torch.zeros(2, ref.HIST_BINS, dtype=torch.float64, device=device)
    hist[0, 30], hist[1, 30] = 1000, 5                          # photometric: 5 points only
    new = ops.odometry_noise_scales(hist, est, backend=backend)
    assert float(new[0]) != 0.01 and float(new[1]) == 0.05
    hist[0] = 0
    hist[0, 0] = 1000                                           # all residuals ~ 0: the floor
    new = ops.odometry_noise_scales(hist, est, floor=(0.003, 0.001), min_count=5, backend=backend)
    assert float(new[0]) == 0.003 and float(new[1]) != 0.05


@pytest.mark.parametrize("backend, device", SCALE_PARAMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_scales_kernel_equals_reference(backend, device, dtype, seed):
    g = seeded(seed + 40)
    hist = (torch.rand(2, ref.HIST_BINS, generator=g) < 0.4) * torch.randint(0, 50, (2, ref.HIST_BINS), generator=g)
    hist[1, : 8 * seed] = 0                                     # medians in different bins
    hist, scales = hist.to(dtype).to(device), (0.001 + torch.rand(2, generator=g, dtype=torch.float64)).to(device)
    for floor, min_count in (((1e-6, 1e-6), 16), ((0.5, 0.002), 1), ((1e-6, 1e-6), 10 ** 6)):
        want = ops.odometry_noise_scales(hist, scales, floor, min_count, backend="torch")
        got = ops.odometry_noise_scales(hist, scales, floor, min_count, backend=backend)
        assert got.dtype == torch.float64 and got.device == scales.device
        torch.testing.assert_close(got, want, rtol=1e-12, atol=0)


@pytest.mark.parametrize("bad, exc, words", [
    (dict(hist=torch.zeros(2, 10, dtype=torch.float64)), ValueError, "hist"),
    (dict(scales=torch.ones(2)), TypeError, "scales"),
    (dict(scales=torch.ones(3, dtype=torch.float64)), ValueError, "scales"),
    (dict(floor=(0.0, 1.0)), ValueError, "floor"),
    (dict(min_count=0), ValueError, "min_count"),
])
def test_noise_scales_bad_input(bad, exc, words):
    args = dict(hist=torch.zeros(2, ref.HIST_BINS, dtype=torch.float64), scales=torch.ones(2, dtype=torch.float64))
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.odometry_noise_scales(**args)


@pytest.mark.parametrize("backend, device", HIST_PARAMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed, stride", [(0, 1), (1, 1), (2, 3)])
def test_histogram_kernel_equals_reference(backend, device, dtype, seed, stride):
    args = make_inputs(n=2000, dtype=dtype, seed=seed + 10, device=device)
    kw = dict(depth_noise=KW["depth_noise"], max_dist=KW["max_dist"], stride=stride)
    want = ops.odometry_residual_histogram(*args, **kw, backend="torch")
    got = ops.odometry_residual_histogram(*args, **kw, backend=backend)
    assert got.shape == (2, ops.ODOMETRY_HISTOGRAM_BINS) and got.device == want.device and got.dtype == dtype
    torch.testing.assert_close(got.sum(1), want.sum(1), rtol=0, atol=0)
    # in fp32 a residual on a bin edge may land in the neighbouring bin (log2 rounding): measured 0 moved
    moved = float((got - want).abs().sum()) / 2 if dtype == torch.float32 else 0.0
    assert moved <= 2 and (dtype == torch.float32 or torch.equal(got, want))
    with ops.trusted_inputs():                  # counted atomically: the same counts on every run
        assert torch.equal(ops.odometry_residual_histogram(*args, **kw, backend=backend), got)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_equals_reference(backend, device, dtype, seed):
    args = make_inputs(n=2000, dtype=dtype, seed=seed + 10, device=device)
    want = ops.odometry_normal_equations(*args, **KW, backend="torch", packed=True)
    got = ops.odometry_normal_equations(*args, **KW, backend=backend, packed=True)
    assert got.shape == (29,) and got.device == want.device and got.dtype == dtype
    # summation order differs (per-thread partial sums): fp32 worst case measured 3e-7 relative
    tol = dict(rtol=2e-5, atol=2e-5 * float(want.abs().max())) if dtype == torch.float32 else {}
    torch.testing.assert_close(got, want, **tol)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_kernel_with_no_association_gives_zeros(backend, device):
    points, intensity, T, *rest = make_inputs(n=100, dtype=torch.float32, device=device)
    behind = points * points.new_tensor([1.0, 1.0, -1.0])
    sums = ops.odometry_normal_equations(behind, intensity, T, *rest, **KW, backend=backend, packed=True)
    hist = ops.odometry_residual_histogram(behind, intensity, T, *rest, KW["depth_noise"], KW["max_dist"],
                                           backend=backend)
    assert not sums.any() and not hist.any()


@pytest.mark.parametrize("backend, device", PARAMS)
def test_a_non_finite_pose_associates_nothing(backend, device):
    points, intensity, T, *rest = make_inputs(n=100, dtype=torch.float32, device=device)
    T = T.clone()
    T[0, 3] = float("nan")                      # unchecked inside trusted_inputs: must not index out of bounds
    with ops.trusted_inputs():
        sums = ops.odometry_normal_equations(points, intensity, T, *rest, **KW, backend=backend, packed=True)
        hist = ops.odometry_residual_histogram(points, intensity, T, *rest, KW["depth_noise"], KW["max_dist"],
                                               backend=backend)
    assert not sums.any() and not hist.any()


@pytest.mark.parametrize("backend, device", PARAMS)
def test_points_without_depth_are_skipped(backend, device):
    points, intensity, *rest = make_inputs(n=300, dtype=torch.float64, seed=5, device=device)
    want = ops.odometry_normal_equations(points, intensity, *rest, **KW, backend=backend, packed=True)
    holes = torch.cat([points, torch.zeros(50, 3, dtype=points.dtype, device=device)])
    got = ops.odometry_normal_equations(holes, torch.cat([intensity, intensity[:50]]), *rest, **KW,
                                        backend=backend, packed=True)
    torch.testing.assert_close(got, want)


UPDATE_PARAMS = backend_device_params("odometry_pose_update")


def _packed(seed, device):
    args = make_inputs(n=2000, dtype=torch.float64, seed=seed, device=device)
    return ops.odometry_normal_equations(*args, **KW, backend="torch", packed=True), args[2]


def test_pose_update_reference_is_the_gauss_newton_step():
    packed, T = _packed(3, "cpu")
    H, b, _, _ = ops.unpack_normal_equations(packed)
    damped = H + torch.eye(6, dtype=H.dtype) * (1e-9 * H.diagonal().abs().max() + 1e-12)
    want = update(T, -torch.linalg.solve(damped, b))
    torch.testing.assert_close(ops.odometry_pose_update(packed, T, backend="torch"), want, rtol=0, atol=1e-9)


@pytest.mark.parametrize("backend, device", UPDATE_PARAMS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_update_kernel_equals_reference(backend, device, seed):
    packed, T = _packed(seed + 20, device)
    for sums in (packed, packed.float()):
        want = ops.odometry_pose_update(sums, T, backend="torch")
        got = ops.odometry_pose_update(sums, T, backend=backend)
        assert got.dtype == torch.float64 and got.device == T.device
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
        assert not torch.equal(got, T)


@pytest.mark.parametrize("backend, device", UPDATE_PARAMS)
def test_pose_update_keeps_the_pose_without_a_step(backend, device):
    packed, T = _packed(4, device)
    few = packed.clone()
    few[28] = 5                                     # fewer than 6 associated points
    nan = packed.clone()
    nan[3] = float("nan")
    for sums in (few, torch.zeros_like(packed), nan):
        with ops.trusted_inputs():
            assert torch.equal(ops.odometry_pose_update(sums, T, backend=backend), T)


@pytest.mark.parametrize("bad, exc, words", [
    (dict(packed=torch.zeros(28)), ValueError, "packed"),
    (dict(T=torch.eye(4)), TypeError, "T"),
    (dict(T=torch.eye(3, dtype=torch.float64)), ValueError, "T"),
    (dict(packed=torch.full((29,), float("nan"))), ValueError, "packed"),
])
def test_pose_update_bad_input(bad, exc, words):
    args = dict(packed=torch.zeros(29), T=torch.eye(4, dtype=torch.float64))
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.odometry_pose_update(**args)


@pytest.mark.parametrize("bad, exc, words", [
    (dict(points=torch.rand(10, 2)), ValueError, "points"),
    (dict(intensity=torch.rand(9)), ValueError, "intensity"),
    (dict(T=torch.eye(3)), ValueError, "T"),
    (dict(ref_normals=torch.rand(H, W)), ValueError, "ref_normals"),
    (dict(ref_gradient=torch.rand(H, W, 3)), ValueError, "ref_gradient"),
    (dict(ref_intensity=torch.rand(H, W).double()), TypeError, "ref_intensity"),
    (dict(points=torch.full((10, 3), float("nan"))), ValueError, "points"),
    (dict(huber_k=0.0), ValueError, "huber_k"),
    (dict(depth_noise=-1.0), ValueError, "depth_noise"),
    (dict(max_dist=-1.0), ValueError, "max_dist"),
    (dict(scales=torch.tensor([0.01, -0.05])), ValueError, "scales"),
    (dict(scales=torch.ones(3)), ValueError, "scales"),
])
def test_bad_input(bad, exc, words):
    args = dict(points=torch.rand(10, 3), intensity=torch.rand(10), T=torch.eye(4), K=torch.eye(3),
                ref_depth=torch.rand(H, W), ref_normals=torch.rand(H, W, 3), ref_intensity=torch.rand(H, W),
                ref_gradient=torch.rand(H, W, 2), scales=torch.tensor([0.01, 0.05]))
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.odometry_normal_equations(**args)
    if not {"huber_k", "weight_geo", "weight_photo"} & set(bad):
        args = {k: v for k, v in args.items() if k not in ("huber_k", "weight_geo", "weight_photo")}
        with pytest.raises(exc, match=words):
            ops.odometry_residual_histogram(**args)


@pytest.mark.parametrize("stride", [0, 1.5])
def test_histogram_bad_stride(stride):
    args = make_inputs(n=50, dtype=torch.float32)
    with pytest.raises(ValueError, match="stride"):
        ops.odometry_residual_histogram(*args, stride=stride)


# ---- pyramids and alignment ------------------------------------------------------------------

def test_half_intrinsics_keeps_a_point_on_its_block():
    K = torch.tensor([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]], dtype=torch.float64)
    p = torch.tensor([0.3, -0.2, 2.0], dtype=torch.float64)
    uv = (K @ p)[:2] / p[2]
    uv2 = (half_intrinsics(K) @ p)[:2] / p[2]
    torch.testing.assert_close(uv2, (uv + 0.5) / 2 - 0.5)


def test_normals_of_a_tilted_plane():
    K = torch.tensor([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    n_true = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64), dim=0)
    depth = plane_depth(K, 48, 64, n_true, 2.0)
    n = normals_from_depth(depth, K)
    inner = n[1:-1, 1:-1].reshape(-1, 3)
    torch.testing.assert_close(inner, n_true.expand_as(inner), atol=1e-9, rtol=0)
    assert not n[0].any() and not n[:, -1].any()


def plane_depth(K, h, w, n, dist):
    """Depth of the plane n . x = -dist (n facing the camera) seen with intrinsics K."""
    rays = vertex_map(torch.ones(h, w, dtype=K.dtype, device=K.device), K)
    return -dist / (rays @ n)


def _pyramids(scene, i, j, dtype=torch.float32, device="cpu"):
    K = torch.tensor(scene.intrinsics.K, dtype=dtype, device=device)
    fi, fj = scene[i], scene[j]
    pyr = [Pyramid.build(torch.from_numpy(f.rgb).to(device, dtype) / 255, torch.from_numpy(f.depth).to(device, dtype), K)
           for f in (fi, fj)]
    return pyr[0], pyr[1], torch.from_numpy(np.linalg.inv(fi.pose) @ fj.pose)


@pytest.fixture(scope="module")
def room():
    return SyntheticScene(seed=0, width=160, height=120, n_frames=60, layout="single_room")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("weight_photo", [0.0, 0.1])
def test_align_recovers_a_known_motion(room, device, weight_photo):
    """From the identity, 7.6 cm / 3.6 deg away, with the photometric term off and light."""
    ref_pyr, cur_pyr, T_true = _pyramids(room, 0, 3, device=device)
    angle = float(rotation_angle(T_true[:3, :3]))
    assert float(T_true[:3, 3].norm()) > 0.05 and angle > math.radians(3)    # a real motion: 7.6 cm, 3.6 deg
    res = align(cur_pyr, ref_pyr, torch.eye(4), OdometryParams(weight_photo=weight_photo))
    E = torch.linalg.inv(T_true) @ res.T
    assert not res.degenerate and res.inlier_fraction > 0.8
    assert float(E[:3, 3].norm()) < 1e-3                                   # < 1 mm
    assert math.degrees(float(rotation_angle(E[:3, :3]))) < 0.05


@pytest.mark.parametrize("device", DEVICES)
def test_a_textureless_plane_is_degenerate(device):
    K = torch.tensor([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]], device=device)
    n = torch.nn.functional.normalize(torch.tensor([0.2, 0.1, -1.0], device=device), dim=0)
    depth = plane_depth(K, 60, 80, n, 1.5)
    grey = torch.full((60, 80), 0.5, device=device)
    pyr = Pyramid.build(grey, depth, K)
    T0 = update(torch.eye(4, dtype=torch.float64), torch.tensor([0, 0, 0.01, 0.02, 0.0, 0.01], dtype=torch.float64))
    res = align(pyr, pyr, T0)
    assert res.degenerate and res.eig_ratio < 1e-6 and res.inliers > 1000


@pytest.mark.parametrize("device", DEVICES)
def test_a_non_finite_guess_is_degenerate_not_a_pose(room, device):
    ref_pyr, cur_pyr, _ = _pyramids(room, 0, 1, device=device)
    T0 = torch.eye(4, dtype=torch.float64)
    T0[0, 3] = float("nan")
    res = align(cur_pyr, ref_pyr, T0)
    assert res.degenerate and res.inliers == 0


@pytest.mark.parametrize("device", DEVICES)
def test_align_estimates_the_noise_of_each_residual(room, device):
    """Gaussian noise of 0.05 added to the current frame's intensity: the finest level's
    photometric scale rises to it (measured 0.051, from the floor 1/255 without), halved per level
    by the 2x2 averaging, while the geometric scale (noise-free synthetic depth) stays at its floor
    and the pose exact (measured 0.09 mm clean, 0.04 mm noisy)."""
    ref_pyr, _, T_true = _pyramids(room, 0, 1, device=device)
    f = room[1]
    K = torch.tensor(room.intrinsics.K, dtype=torch.float32, device=device)
    rgb = torch.from_numpy(f.rgb).float().to(device) / 255
    found = []
    for noise in (0.0, 0.05):
        grey = to_grey(rgb) + noise * torch.randn(rgb.shape[:2], generator=seeded(0)).to(device)
        scales = initial_scales(3, device)
        res = align(Pyramid.build(grey, torch.from_numpy(f.depth).float().to(device), K), ref_pyr,
                    torch.eye(4, dtype=torch.float64), scales=scales)
        E = torch.linalg.inv(T_true) @ res.T
        assert float(E[:3, 3].norm()) < 1e-4
        found.append(scales.cpu())
    clean, noisy = found
    assert float(clean[0, 1]) < 0.005 and 0.04 < float(noisy[0, 1]) < 0.055
    assert float(noisy[1, 1]) < float(noisy[0, 1]) and float(noisy[2, 1]) < float(noisy[1, 1])
    floor = OdometryParams().noise_floor[0]
    assert float(noisy[0, 0]) == pytest.approx(floor) and float(noisy[2, 0]) == pytest.approx(floor / 4)


@pytest.mark.parametrize("threads", [2, 3])
def test_cpu_ranges_over_host_threads_give_the_one_launch_result(monkeypatch, threads):
    """On the CPU the rows of the normal equations and of the histogram are split into ranges
    launched from host threads (a histogram per range): the same rows, so the same sums."""
    from plgslam.kernels.warp import odometry as K
    args = make_inputs(n=2000, dtype=torch.float32, seed=21)
    hist_kw = dict(depth_noise=KW["depth_noise"], max_dist=KW["max_dist"], stride=1)
    one = (ops.odometry_normal_equations(*args, **KW, backend="warp", packed=True),
           ops.odometry_residual_histogram(*args, **hist_kw, backend="warp"))
    monkeypatch.setattr(K, "MIN_POINTS_PER_JOB", 16)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        assert len(K.row_spans(K.threads_for(2000, torch.device("cpu")), 2000, torch.device("cpu"))) == threads
        split = (ops.odometry_normal_equations(*args, **KW, backend="warp", packed=True),
                 ops.odometry_residual_histogram(*args, **hist_kw, backend="warp"))
    finally:
        torch.set_num_threads(before)
    assert torch.equal(split[0], one[0]) and torch.equal(split[1], one[1])
    assert one[1].sum() > 0
