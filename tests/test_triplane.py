"""Tri-plane sampling: the torch reference against ground truth, then every kernel backend
against the reference (values and gradients, fp64 gradcheck, edge cases)."""
import pytest
import torch
from _common import backend_device_params, seeded

from plgslam import ops
from plgslam.kernels.reference.triplane import triplane_sample as ref_sample
from plgslam.kernels.reference.triplane import triplane_sample_grid_sample

PARAMS = backend_device_params("triplane_sample")


def make_inputs(n=200, res=((5, 4, 3), (9, 7, 6)), channels=4, dtype=torch.float64, seed=0, margin=0.0):
    g = seeded(seed)
    layout = ops.PlaneLayout(res, channels)
    feats = torch.randn(layout.num_texels, channels, dtype=dtype, generator=g)
    pts = margin + (1 - 2 * margin) * torch.rand(n, 3, dtype=dtype, generator=g)
    return pts, feats, layout


def brute_force(points, feats, layout):
    out = torch.zeros(points.shape[0], layout.out_channels, dtype=feats.dtype)
    for i, u in enumerate(points.tolist()):
        if min(u) < 0 or max(u) > 1:
            continue
        for l, res in enumerate(layout.resolutions):
            for p, (a, b) in enumerate(ops.PLANE_AXES):
                plane = layout.plane(feats, l, p)
                x, y = u[a] * (res[a] - 1), u[b] * (res[b] - 1)
                c0, r0 = min(int(x), res[a] - 2), min(int(y), res[b] - 2)
                fx, fy = x - c0, y - r0
                v = (plane[r0, c0] * (1 - fx) * (1 - fy) + plane[r0, c0 + 1] * fx * (1 - fy)
                     + plane[r0 + 1, c0] * (1 - fx) * fy + plane[r0 + 1, c0 + 1] * fx * fy)
                out[i, l * layout.channels:(l + 1) * layout.channels] += v
    return out


def test_reference_matches_brute_force():
    pts, feats, layout = make_inputs(n=50)
    pts[:5] = torch.tensor([0.0, 1.0, 0.5], dtype=pts.dtype)  # faces
    pts[5:8] = -0.1  # outside
    torch.testing.assert_close(ref_sample(pts, feats, layout), brute_force(pts, feats, layout))


def test_reference_is_exact_on_a_linear_field():
    layout = ops.PlaneLayout(((6, 5, 4),), 2)
    feats = torch.zeros(layout.num_texels, 2, dtype=torch.float64)
    coef = [(0.3, -0.7), (1.1, 0.2), (-0.5, 0.9)]  # (per column, per row) of each plane
    for p, (h, w) in enumerate(layout.plane_shapes):
        rr, cc = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
        plane = layout.plane(feats, 0, p)
        plane[..., 0] = coef[p][0] * cc + coef[p][1] * rr
        plane[..., 1] = 2.0
    pts = torch.rand(300, 3, dtype=torch.float64, generator=seeded(1))
    n = torch.tensor(layout.resolutions[0], dtype=torch.float64) - 1
    s = pts * n
    want = sum(coef[p][0] * s[:, a] + coef[p][1] * s[:, b] for p, (a, b) in enumerate(ops.PLANE_AXES))
    out = ref_sample(pts, feats, layout)
    torch.testing.assert_close(out[:, 0], want, atol=1e-12, rtol=0)
    torch.testing.assert_close(out[:, 1], torch.full_like(want, 6.0))


def test_reference_equals_grid_sample_inside():
    pts, feats, layout = make_inputs(n=500, margin=1e-3)
    planes = [[layout.plane(feats, l, p).permute(2, 0, 1)[None].contiguous() for p in range(3)]
              for l in range(layout.num_levels)]
    torch.testing.assert_close(ref_sample(pts, feats, layout), triplane_sample_grid_sample(pts, planes, layout))


def test_outside_points_give_zero_values_and_gradients():
    pts, feats, layout = make_inputs(n=6)
    pts = torch.tensor([[-1e-6, 0.5, 0.5], [0.5, 1.0 + 1e-6, 0.5], [0.5, 0.5, 3.0],
                        [0.2, 0.3, 0.4], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    pts.requires_grad_()
    feats.requires_grad_()
    out = ops.triplane_sample(pts, feats, layout, backend="torch")
    assert (out[:3] == 0).all() and (out[3:].abs().sum(-1) > 0).all()
    out.sum().backward()
    assert (pts.grad[:3] == 0).all()


def test_reference_gradcheck():
    pts, feats, layout = make_inputs(n=20, res=((4, 3, 5),), channels=2, margin=0.01)
    pts.requires_grad_()
    feats.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, f: ref_sample(p, f, layout), (pts, feats))


def test_layout_from_box():
    layout = ops.PlaneLayout.from_box([7.2, 7.2, 3.6], [0.24, 0.06], channels=32)
    assert layout.resolutions == ((31, 31, 16), (121, 121, 61))
    assert layout.plane_shapes[1] == (16, 31)  # xz: rows along z, columns along x
    assert layout.num_texels == sum(h * w for h, w in layout.plane_shapes)
    assert layout.out_channels == 64


@pytest.mark.parametrize("bad, exc, words", [
    (dict(points=torch.rand(10, 2)), ValueError, "points"),
    (dict(points=torch.rand(10)), ValueError, "points"),
    (dict(points=torch.rand(10, 3).half()), TypeError, "points"),
    (dict(points=torch.full((4, 3), float("nan"))), ValueError, "NaN"),
    (dict(features=torch.rand(10, 4)), ValueError, "features"),
    (dict(features=torch.rand(10, 4, 1)), ValueError, "features"),
    (dict(features="planes"), TypeError, "features"),
    (dict(layout=((5, 4, 3),)), TypeError, "layout"),
    (dict(backend="cuda"), ValueError, "backend"),
])
def test_bad_input(bad, exc, words):
    pts, feats, layout = make_inputs(n=10, dtype=torch.float32)
    args = dict(points=pts, features=feats, layout=layout)
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.triplane_sample(**args)


def test_bad_dtype_mix_and_layout():
    pts, feats, layout = make_inputs(n=10, dtype=torch.float32)
    with pytest.raises(TypeError, match="features"):
        ops.triplane_sample(pts, feats.double(), layout)
    with pytest.raises(ValueError, match="at least one level"):
        ops.PlaneLayout((), 4)
    with pytest.raises(ValueError, match="channels"):
        ops.PlaneLayout(((4, 4, 4),), 0)
    with pytest.raises(ValueError, match=">= 2"):
        ops.PlaneLayout(((4, 1, 4),), 4)


# ---- kernel backends against the reference -------------------------------------------------

def _compare(backend, device, pts, feats, layout, atol, rtol):
    pts, feats = pts.to(device), feats.to(device)
    outs, grads = [], []
    gout = torch.randn(pts.shape[0], layout.out_channels, dtype=pts.dtype, generator=seeded(7)).to(device)
    for b in ("torch", backend):
        p = pts.clone().requires_grad_()
        f = feats.clone().requires_grad_()
        o = ops.triplane_sample(p, f, layout, backend=b)
        o.backward(gout)
        outs.append(o.detach())
        grads.append((p.grad, f.grad))
    torch.testing.assert_close(outs[1], outs[0], atol=atol, rtol=rtol)
    torch.testing.assert_close(grads[1][1], grads[0][1], atol=atol, rtol=rtol)
    # d/dpoints sums 3 L C terms of size |g| |f| (n - 1) that largely cancel: at 2000 points x 4
    # levels x 32 channels (|grad| up to 5e3) fp32 round-off alone puts the torch reference 1.4e-2
    # from fp64 and backends differ from it by up to 6e-4 (Warp, CPU) and 1.03e-2 (Taichi on an
    # H100, atomics in another order: 2.05e-6 of the scale), so atol grows with the gradient scale
    gscale = float(grads[0][0].abs().max()) if grads[0][0].numel() else 0.0
    torch.testing.assert_close(grads[1][0], grads[0][0], atol=max(atol * 10, 4e-6 * gscale), rtol=rtol)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("n, res, channels", [
    (1, ((2, 2, 2),), 1), (300, ((5, 4, 3), (9, 7, 6)), 4),
    (2000, ((31, 31, 16), (61, 61, 31), (31, 31, 16), (121, 121, 61)), 32),
    (333, ((31, 31, 16), (61, 61, 31)), 64),       # two warps a point where CUDA sums over warps
])
def test_backend_matches_reference(backend, device, n, res, channels):
    pts, feats, layout = make_inputs(n=n, res=res, channels=channels, dtype=torch.float32, seed=n)
    pts = pts * 1.1 - 0.05  # some points outside
    # outputs sum 12 unit-scale bilinear samples that can cancel to ~1e-4: fp32 summation order
    # then decides the last digits; Taichi on CUDA (H200) was measured 2.3e-5 off at 4 levels x 32
    # channels, Warp bit-equal
    atol = 5e-5 if channels >= 32 else 1e-5
    _compare(backend, device, pts, feats, layout, atol=atol, rtol=1e-5)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_on_texel_borders_and_faces(backend, device):
    layout = ops.PlaneLayout(((5, 4, 3), (9, 7, 6)), 3)
    g = seeded(3)
    feats = torch.randn(layout.num_texels, 3, generator=g)
    k = torch.randint(0, 8, (400, 3), generator=g).float()
    pts = (k / 8).clamp(0, 1)  # lattice vertices of the fine level, on both faces too
    pts[::3, 1] = torch.rand(len(pts[::3]), generator=g)
    _compare(backend, device, pts, feats, layout, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("n, channels", [(12, 2), (150, 32)])
def test_backend_gradcheck_fp64(backend, device, n, channels):
    """(150 points x 2 levels x 32 channels is past the size below which the CPU kernels run
    serially, so Taichi's CPU backward takes its per-thread gradient copies.)"""
    pts, feats, layout = make_inputs(n=n, res=((4, 3, 5), (3, 4, 3)), channels=channels, margin=0.01)
    pts = pts.to(device).requires_grad_()
    feats = feats.to(device).requires_grad_()
    assert torch.autograd.gradcheck(lambda p, f: ops.triplane_sample(p, f, layout, backend=backend), (pts, feats))


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_feature_gradient_alone(backend, device):
    pts, feats, layout = make_inputs(n=2000, res=((31, 31, 16), (61, 61, 31)), channels=32, dtype=torch.float32)
    gout = torch.randn(pts.shape[0], layout.out_channels, generator=seeded(8))
    grads = []
    for b in ("torch", backend):
        f = feats.clone().to(device).requires_grad_()
        ops.triplane_sample(pts.to(device), f, layout, backend=b).backward(gout.to(device))
        grads.append(f.grad)
    torch.testing.assert_close(grads[1], grads[0], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_point_gradient_alone(backend, device):
    """Tracking's case: features frozen, d/dpoints only; some points outside the box."""
    pts, feats, layout = make_inputs(n=1000, res=((31, 31, 16), (61, 61, 31)), channels=32, dtype=torch.float32)
    pts = pts * 1.1 - 0.05
    gout = torch.randn(pts.shape[0], layout.out_channels, generator=seeded(9))
    grads = []
    for b in ("torch", backend):
        p = pts.clone().to(device).requires_grad_()
        ops.triplane_sample(p, feats.to(device), layout, backend=b).backward(gout.to(device))
        grads.append(p.grad.cpu())
    assert (grads[0] == 0).all(-1).any() and (grads[0] != 0).any()     # outside points and inside ones
    scale = float(grads[0].abs().max())       # the d/dpoints round-off bound of _compare
    torch.testing.assert_close(grads[1], grads[0], atol=4e-6 * scale, rtol=1e-5)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_non_contiguous_and_empty(backend, device):
    pts, feats, layout = make_inputs(n=100, dtype=torch.float32)
    wide = torch.cat([pts, pts], dim=1).to(device)[:, ::2]  # strided view (100, 3)
    assert not wide.is_contiguous()
    fwide = torch.cat([feats, feats], dim=1).to(device)[:, ::2]
    torch.testing.assert_close(ops.triplane_sample(wide, fwide, layout, backend=backend),
                               ref_sample(wide, fwide, layout), atol=1e-5, rtol=1e-5)
    empty = torch.zeros(0, 3, device=device, requires_grad=True)
    f = feats.to(device).requires_grad_()
    out = ops.triplane_sample(empty, f, layout, backend=backend)
    assert out.shape == (0, layout.out_channels)
    out.sum().backward()
    assert f.grad is not None and (f.grad == 0).all()
