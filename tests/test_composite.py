"""SDF-to-density compositing: reference against ground truth, kernel backends against it."""
import pytest
import torch
from _common import backend_device_params, seeded

from plgslam import ops
from plgslam.kernels.reference.composite import composite as ref_composite
from plgslam.kernels.reference.composite import composite_cumprod

PARAMS = backend_device_params("composite")


def make_inputs(r=64, k=40, dtype=torch.float64, seed=0, surface=None):
    g = seeded(seed)
    z = torch.sort(0.2 + 3 * torch.rand(r, k, dtype=dtype, generator=g), dim=-1).values
    if surface is None:
        surface = 0.5 + 2 * torch.rand(r, 1, dtype=dtype, generator=g)
    sdf = ((surface - z) / 0.1).clamp(-1, 1) + 0.05 * torch.randn(r, k, dtype=dtype, generator=g)
    rgb = torch.rand(r, k, 3, dtype=dtype, generator=g)
    return sdf, rgb, z, torch.tensor(0.1, dtype=dtype)


def test_step_sdf_renders_depth_at_the_surface():
    z = torch.linspace(0.5, 3.0, 501, dtype=torch.float64).repeat(8, 1)
    surf = torch.linspace(1.0, 2.5, 8, dtype=torch.float64)[:, None]
    sdf = ((surf - z) / 0.06).clamp(-1, 1)
    rgb = torch.zeros(8, 501, 3, dtype=torch.float64)
    rgb[..., 1] = 1.0
    depth, color = ops.composite(sdf, rgb, z, 0.02, backend="torch")
    assert (depth - surf[:, 0]).abs().max() < 0.01  # within 2 sample spacings (5 mm)
    assert (color[:, 1] > 0.99).all()  # the weights sum to ~1: the ray is absorbed at the surface


def test_reference_equals_cumprod_baseline():
    sdf, rgb, z, beta = make_inputs()
    d0, c0, w0 = ref_composite(sdf, rgb, z, beta)
    d1, c1, w1 = composite_cumprod(sdf, rgb, z, beta)
    # the baseline adds 1e-10 inside its cumprod: measured worst case 4e-9
    torch.testing.assert_close(w0, w1, atol=1e-8, rtol=0)
    torch.testing.assert_close(d0, d1, atol=1e-8, rtol=0)
    torch.testing.assert_close(c0, c1, atol=1e-8, rtol=0)


def test_weights_sum_to_at_most_one_and_equal_transmittance_drop():
    sdf, rgb, z, beta = make_inputs()
    _, _, w = ops.composite(sdf, rgb, z, beta, return_weights=True, backend="torch")
    sigma = torch.sigmoid(-sdf / beta) / beta
    torch.testing.assert_close(w.sum(-1), 1 - torch.exp(-sigma.sum(-1)))


def test_reference_gradcheck():
    sdf, rgb, z, beta = make_inputs(r=5, k=7)
    args = (sdf.requires_grad_(), rgb.requires_grad_(), beta.requires_grad_())
    assert torch.autograd.gradcheck(lambda s, c, b: ref_composite(s, c, z, b), args)


@pytest.mark.parametrize("bad, exc, words", [
    (dict(sdf=torch.rand(4, 5, 1)), ValueError, "sdf"),
    (dict(rgb=torch.rand(4, 5, 4)), ValueError, "rgb"),
    (dict(z=torch.rand(4, 6)), ValueError, "z"),
    (dict(beta=-0.1), ValueError, "beta"),
    (dict(beta=torch.tensor([0.1, 0.2])), ValueError, "beta"),
    (dict(sdf=torch.full((4, 5), float("nan"))), ValueError, "sdf"),
    (dict(rgb=torch.rand(4, 5, 3).double()), TypeError, "rgb"),
    (dict(z=torch.ones(4, 5, dtype=torch.int64)), TypeError, "z"),
    (dict(beta=float("inf")), ValueError, "beta"),
])
def test_bad_input(bad, exc, words):
    args = dict(sdf=torch.rand(4, 5), rgb=torch.rand(4, 5, 3), z=torch.rand(4, 5), beta=0.1)
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.composite(**args)


# ---- kernel backends against the reference -------------------------------------------------

def _run(backend, sdf, rgb, z, beta, gouts):
    s, c, b = (t.clone().requires_grad_() for t in (sdf, rgb, beta))
    outs = ops.composite(s, c, z, b, return_weights=True, backend=backend)
    torch.autograd.backward(outs, gouts)
    return [o.detach() for o in outs], (s.grad, c.grad, b.grad)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("r, k", [(1, 1), (50, 40), (700, 48), (64, 200)])
def test_backend_matches_reference(backend, device, r, k):
    sdf, rgb, z, beta = (t.to(device) for t in make_inputs(r, k, dtype=torch.float32, seed=k))
    g = seeded(9)
    gouts = [torch.randn(r, generator=g), torch.randn(r, 3, generator=g), torch.randn(r, k, generator=g)]
    gouts = [t.to(device) for t in gouts]
    (o0, g0), (o1, g1) = _run("torch", sdf, rgb, z, beta, gouts), _run(backend, sdf, rgb, z, beta, gouts)
    for a, b in zip(o1, o0):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_gradcheck_fp64(backend, device):
    sdf, rgb, z, beta = (t.to(device) for t in make_inputs(r=4, k=9))
    args = (sdf.requires_grad_(), rgb.requires_grad_(), beta.requires_grad_())
    assert torch.autograd.gradcheck(
        lambda s, c, b: ops.composite(s, c, z, b, return_weights=True, backend=backend), args)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_non_contiguous_and_empty(backend, device):
    sdf, rgb, z, beta = (t.to(device) for t in make_inputs(r=30, k=10, dtype=torch.float32))
    sdf_t = sdf.t().contiguous().t()  # column-major view
    assert not sdf_t.is_contiguous()
    for a, b in zip(ops.composite(sdf_t, rgb, z, beta, backend=backend), ref_composite(sdf, rgb, z, beta)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    e = torch.zeros(0, 10, device=device, requires_grad=True)
    d, c = ops.composite(e, torch.zeros(0, 10, 3, device=device), torch.zeros(0, 10, device=device),
                         beta, backend=backend)
    assert d.shape == (0,) and c.shape == (0, 3)
