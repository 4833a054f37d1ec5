"""Smoothness loss: reference against known values, kernel backends against it."""
import pytest
import torch
from _common import backend_device_params, seeded

from plgslam import ops
from plgslam.kernels.reference.smoothness import smoothness_loss as ref_loss

PARAMS = backend_device_params("smoothness_loss")


def make_inputs(res=((6, 5, 4), (11, 9, 7)), channels=3, size=3, dtype=torch.float64, seed=0):
    g = seeded(seed)
    layout = ops.PlaneLayout(res, channels)
    feats = torch.randn(layout.num_texels, channels, dtype=dtype, generator=g)
    return feats, layout, ops.random_regions(layout, size, generator=g)


def test_constant_planes_give_zero():
    feats, layout, regions = make_inputs()
    assert float(ops.smoothness_loss(torch.full_like(feats, 2.5), layout, regions, backend="torch")) == 0.0


def test_ramp_gives_the_known_value():
    layout = ops.PlaneLayout(((8, 6, 5),), 1)
    feats = torch.zeros(layout.num_texels, 1, dtype=torch.float64)
    for p, (h, w) in enumerate(layout.plane_shapes):
        rr, cc = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
        layout.plane(feats, 0, p)[..., 0] = 0.3 * rr - 0.4 * cc
    regions = ops.random_regions(layout, 3, generator=seeded(2))
    loss = ops.smoothness_loss(feats, layout, regions, backend="torch")
    assert abs(float(loss) - (0.3 ** 2 + 0.4 ** 2)) < 1e-12


def test_brute_force_and_skipped_planes():
    feats, layout, regions = make_inputs()
    regions[1] = 0  # plane 1 skipped
    total, count = 0.0, 0
    for p, (r0, c0, h, w) in enumerate(regions.tolist()):
        pl = layout.plane(feats, p // 3, p % 3)
        for r in range(r0, r0 + h):
            for c in range(c0, c0 + w):
                total += float(((pl[r + 1, c] - pl[r, c]) ** 2).sum() + ((pl[r, c + 1] - pl[r, c]) ** 2).sum())
                count += 1
    assert abs(float(ops.smoothness_loss(feats, layout, regions, backend="torch")) - total / count) < 1e-10


def test_reference_gradcheck():
    feats, layout, regions = make_inputs(res=((4, 3, 4),), channels=2, size=2)
    assert torch.autograd.gradcheck(lambda f: ref_loss(f, layout, regions), (feats.requires_grad_(),))


def test_bad_input():
    feats, layout, regions = make_inputs(dtype=torch.float32)
    with pytest.raises(ValueError, match="regions"):
        ops.smoothness_loss(feats, layout, regions[:2])
    bad = regions.clone()
    bad[0] = torch.tensor([0, 0, 10, 1])
    with pytest.raises(ValueError, match=r"regions\[0\]"):
        ops.smoothness_loss(feats, layout, bad)
    with pytest.raises(TypeError, match="regions"):
        ops.smoothness_loss(feats, layout, regions.float())
    with pytest.raises(ValueError, match="features"):
        ops.smoothness_loss(feats[:-1], layout, regions)
    with pytest.raises(ValueError, match="NaN"):
        ops.smoothness_loss(feats * float("nan"), layout, regions)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("res, channels, size", [
    (((3, 3, 3),), 1, 1), (((6, 5, 4), (11, 9, 7)), 3, 3),
    (((31, 31, 16), (121, 121, 61)), 32, 32),
])
def test_backend_matches_reference(backend, device, res, channels, size):
    feats, layout, regions = make_inputs(res, channels, size, dtype=torch.float32, seed=channels)
    feats = feats.to(device)
    out = []
    for b in ("torch", backend):
        f = feats.clone().requires_grad_()
        loss = ops.smoothness_loss(f, layout, regions, backend=b)
        loss.backward()
        out.append((loss.detach(), f.grad))
    torch.testing.assert_close(out[1][0], out[0][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[1][1], out[0][1], atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_gradcheck_fp64_and_non_contiguous(backend, device):
    feats, layout, regions = make_inputs(res=((4, 3, 4), (5, 4, 3)), channels=2, size=2)
    feats = feats.to(device)
    assert torch.autograd.gradcheck(lambda f: ops.smoothness_loss(f, layout, regions, backend=backend),
                                    (feats.clone().requires_grad_(),))
    wide = torch.stack([feats, feats], -1).flatten(1)[:, ::2]  # a strided view equal to feats
    assert not wide.is_contiguous() and torch.equal(wide, feats)
    torch.testing.assert_close(ops.smoothness_loss(wide, layout, regions, backend=backend),
                               ref_loss(feats, layout, regions))
