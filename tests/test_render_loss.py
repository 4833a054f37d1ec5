"""The fused render-loss: the reference against a per-sample loop, kernel backends against the
reference (values and gradients, through the loss and the rendered depth and colour)."""
import pytest
import torch
from _common import backend_device_params, seeded

from plgslam import ops
from plgslam.kernels.reference.composite import composite
from plgslam.kernels.reference.render_loss import render_loss as ref_render_loss

PARAMS = backend_device_params("render_loss")
TR = 0.1


def make_inputs(r=64, k=40, dtype=torch.float64, seed=0):
    """Rays around a surface, a fifth without depth, a quarter masked out."""
    g = seeded(seed)
    z = torch.sort(0.2 + 3 * torch.rand(r, k, dtype=dtype, generator=g), dim=-1).values
    surface = 0.5 + 2 * torch.rand(r, dtype=dtype, generator=g)
    sdf = ((surface[:, None] - z) / TR).clamp(-1, 1) + 0.1 * torch.randn(r, k, dtype=dtype, generator=g)
    rgb = torch.rand(r, k, 3, dtype=dtype, generator=g)
    color = torch.rand(r, 3, dtype=dtype, generator=g)
    depth = torch.where(torch.rand(r, generator=g, dtype=dtype) < 0.2, torch.zeros_like(surface),
                        surface + 0.02 * torch.randn(r, dtype=dtype, generator=g))
    mask = torch.rand(r, generator=g) > 0.25
    weights = torch.tensor([1.0, 0.3, 5.0, 200.0, 10.0], dtype=dtype)
    return sdf, rgb, z, torch.tensor(0.1, dtype=dtype), color, depth, mask, weights


def looped_terms(sdf, rgb, z, beta, color, depth, mask):
    """The five terms by plain loops over rays and samples (an oracle independent of the masks)."""
    d, c, _ = composite(sdf, rgb, z, beta)
    sums, counts = [0.0] * 5, [0] * 5
    for r in range(sdf.shape[0]):
        if not mask[r]:
            continue
        sums[0] += float(((c[r] - color[r]) ** 2).sum())
        counts[0] += 1
        D = float(depth[r])
        if D <= 0:
            continue
        sums[1] += float((d[r] - D) ** 2)
        counts[1] += 1
        for k in range(sdf.shape[1]):
            s, zk = float(sdf[r, k]), float(z[r, k])
            err = (s * TR - (D - zk)) ** 2
            if zk < D - TR:
                sums[2], counts[2] = sums[2] + (s - 1) ** 2, counts[2] + 1
            if abs(zk - D) <= 0.4 * TR:
                sums[3], counts[3] = sums[3] + err, counts[3] + 1
            elif abs(zk - D) <= TR:
                sums[4], counts[4] = sums[4] + err, counts[4] + 1
    return torch.tensor([s / max(n, 1) for s, n in zip(sums, counts)], dtype=torch.float64), counts


def test_reference_equals_the_looped_terms():
    sdf, rgb, z, beta, color, depth, mask, w = make_inputs(r=40, k=30)
    want, counts = looped_terms(sdf, rgb, z, beta, color, depth, mask)
    assert min(counts) > 0                       # every term is exercised
    loss, parts, d, c = ref_render_loss(sdf, rgb, z, beta, color, depth, mask, TR, w)
    torch.testing.assert_close(parts, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(loss, (want * w).sum(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(torch.stack([d, *c.T]), torch.stack([*composite(sdf, rgb, z, beta)[:1],
                                                                     *composite(sdf, rgb, z, beta)[1].T]))


def test_an_empty_mask_gives_zero_loss_and_gradients():
    sdf, rgb, z, beta, color, depth, mask, w = make_inputs(r=10, k=8)
    s = sdf.clone().requires_grad_()
    loss, parts, _, _ = ops.render_loss(s, rgb, z, beta, color, depth, torch.zeros_like(mask), TR, w, backend="torch")
    loss.backward()
    assert float(loss.detach()) == 0 and not parts.any() and not s.grad.any()


def _run(backend, inputs, g_depth, g_color):
    sdf, rgb, z, beta, color, depth, mask, w = inputs
    s, c, b = (t.clone().requires_grad_() for t in (sdf, rgb, beta))
    loss, parts, d, col = ops.render_loss(s, c, z, b, color, depth, mask, TR, w, backend=backend)
    (loss + (d * g_depth).sum() + (col * g_color).sum()).backward()
    return (loss.detach(), parts, d.detach(), col.detach()), (s.grad, c.grad, b.grad)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("r, k, seed", [(1, 1, 0), (300, 40, 1), (64, 200, 2)])
def test_backend_matches_reference(backend, device, dtype, r, k, seed):
    inputs = [t.to(device, dtype if t.is_floating_point() else t.dtype) for t in make_inputs(r, k, seed=seed)]
    g = seeded(seed + 10)
    g_depth, g_color = (t.to(device, dtype) for t in (torch.randn(r, generator=g), torch.randn(r, 3, generator=g)))
    (o0, g0), (o1, g1) = _run("torch", inputs, g_depth, g_color), _run(backend, inputs, g_depth, g_color)
    tol = dict(atol=1e-5, rtol=1e-5) if dtype == torch.float32 else dict(atol=1e-10, rtol=1e-10)
    for a, b in zip(o1, o0):
        torch.testing.assert_close(a, b, **tol)
    for a, b in zip(g1, g0):
        # fp32: the scans and the beta sum (12k samples) in another order; measured worst case over
        # these cases, Warp and Taichi: 3.1e-5 absolute (beta), 2.3e-5 on the SDF gradients
        torch.testing.assert_close(a, b, **(dict(atol=1e-4, rtol=1e-4) if dtype == torch.float32 else tol))


@pytest.mark.parametrize("backend, device", PARAMS + [pytest.param("torch", "cpu", id="torch-cpu")])
def test_gradcheck_fp64(backend, device):
    sdf, rgb, z, beta, color, depth, mask, w = (t.to(device) for t in make_inputs(r=6, k=9, seed=3))
    g = seeded(4)
    g_depth, g_color = torch.randn(6, generator=g, dtype=torch.float64).to(device), \
        torch.randn(6, 3, generator=g, dtype=torch.float64).to(device)

    def f(s, c, b):
        loss, _, d, col = ops.render_loss(s, c, z, b, color, depth, mask, TR, w, backend=backend)
        return loss + (d * g_depth).sum() + (col * g_color).sum()
    assert torch.autograd.gradcheck(f, (sdf.requires_grad_(), rgb.requires_grad_(), beta.requires_grad_()))


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_empty_input(backend, device):
    e = torch.zeros(0, 10, device=device)
    loss, parts, d, c = ops.render_loss(e, torch.zeros(0, 10, 3, device=device), e, 0.1, torch.zeros(0, 3, device=device),
                                        torch.zeros(0, device=device), torch.zeros(0, dtype=torch.bool, device=device),
                                        TR, [1.0] * 5, backend=backend)
    assert float(loss) == 0 and parts.shape == (5,) and d.shape == (0,) and c.shape == (0, 3)


@pytest.mark.parametrize("bad, exc, words", [
    (dict(color=torch.rand(4, 4)), ValueError, "color"),
    (dict(depth=torch.rand(5)), ValueError, "depth"),
    (dict(mask=torch.ones(4)), TypeError, "mask"),
    (dict(mask=torch.ones(5, dtype=torch.bool)), ValueError, "mask"),
    (dict(truncation=0.0), ValueError, "truncation"),
    (dict(weights=[1.0, 1.0]), ValueError, "weights"),
    (dict(depth=torch.full((4,), float("nan"))), ValueError, "depth"),
    (dict(z=torch.rand(4, 6)), ValueError, "z"),
])
def test_bad_input(bad, exc, words):
    args = dict(sdf=torch.rand(4, 5), rgb=torch.rand(4, 5, 3), z=torch.rand(4, 5), beta=0.1, color=torch.rand(4, 3),
                depth=torch.rand(4), mask=torch.ones(4, dtype=torch.bool), truncation=0.1, weights=[1.0] * 5)
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.render_loss(**args)
