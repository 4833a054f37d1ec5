"""Ray sampling: properties of the reference, and kernel backends equal to it."""
import pytest
import torch
from _common import backend_device_params, seeded

from plgslam import ops

PARAMS = backend_device_params("sample_along_rays")


def make_depth(r=500, seed=0, missing=0.2, dtype=torch.float32):
    g = seeded(seed)
    d = 0.5 + 4 * torch.rand(r, generator=g, dtype=dtype)
    d[torch.rand(r, generator=g) < missing] = 0
    return d


def test_sorted_inside_bounds_and_concentrated():
    d = make_depth()
    z = ops.sample_along_rays(d, 0.1, 6.0, 32, 8, band=0.05, seed=3, backend="torch")
    assert z.shape == (500, 40)
    assert (z[:, 1:] >= z[:, :-1]).all()
    assert (z >= 0.1).all() and (z <= 6.0).all()
    valid = d > 0
    near_surface = ((z - d[:, None]).abs() <= 0.05).sum(-1)
    assert (near_surface[valid] >= 8).all()
    # a stratified sample lands in a 10 cm band with probability about 0.1/5.9*32 = 0.54,
    # so the surface band holds far more samples than the rest of the ray
    assert near_surface[valid].float().mean() < 8 + 2


def test_missing_depth_gives_stratified_samples_over_the_ray():
    d = torch.zeros(100)
    z = ops.sample_along_rays(d, 1.0, 5.0, 16, 8, seed=1, backend="torch")
    hist = torch.histc(z, bins=8, min=1.0, max=5.0)
    assert hist.min() >= 0.7 * hist.max()  # even coverage (each bin holds 300 samples)


def test_per_ray_bounds_and_clipped_band():
    d = torch.tensor([0.3, 2.0, 9.0])
    near, far = torch.tensor([0.2, 1.0, 1.0]), torch.tensor([1.0, 3.0, 4.0])
    z = ops.sample_along_rays(d, near, far, 4, 4, band=0.5, seed=0, backend="torch")
    assert (z >= near[:, None]).all() and (z <= far[:, None]).all()
    assert ((z[2] >= 3.5) & (z[2] <= 4.0)).sum() >= 4  # depth beyond far: band clipped at far


def test_seed_reproducible_and_jitter_off_is_midpoints():
    d = make_depth(50)
    a = ops.sample_along_rays(d, 0.1, 6.0, 8, 4, seed=5, backend="torch")
    b = ops.sample_along_rays(d, 0.1, 6.0, 8, 4, seed=5, backend="torch")
    c = ops.sample_along_rays(d, 0.1, 6.0, 8, 4, seed=6, backend="torch")
    assert torch.equal(a, b) and not torch.equal(a, c)
    m = ops.sample_along_rays(torch.zeros(2), 0.0, 8.0, 8, 0, jitter=False, backend="torch")
    torch.testing.assert_close(m[0], torch.arange(8) + 0.5)


def test_hash_jitter_is_uniform():
    from plgslam.kernels.reference.raysample import hash_uniform, seed_key
    u = hash_uniform(seed_key(11), torch.arange(200000))
    assert 0 <= float(u.min()) and float(u.max()) < 1
    hist = torch.histc(u, bins=20, min=0, max=1)
    assert (hist - 10000).abs().max() < 500  # about 5 sigma of a binomial count


@pytest.mark.parametrize("bad, exc, words", [
    (dict(depth=torch.rand(4, 2)), ValueError, "depth"),
    (dict(depth=torch.tensor([1.0, float("nan")])), ValueError, "depth"),
    (dict(depth=torch.ones(3, dtype=torch.int32)), TypeError, "depth"),
    (dict(near=2.0, far=1.0), ValueError, "near and far"),
    (dict(near=torch.zeros(5)), ValueError, "near"),
    (dict(n_stratified=0), ValueError, "n_stratified"),
    (dict(n_surface=-1), ValueError, "n_surface"),
    (dict(band=-0.1), ValueError, "band"),
    (dict(seed=1.5), TypeError, "seed"),
])
def test_bad_input(bad, exc, words):
    args = dict(depth=torch.ones(3), near=0.1, far=5.0)
    args.update(bad)
    with pytest.raises(exc, match=words):
        ops.sample_along_rays(**args)


@pytest.mark.parametrize("backend, device", PARAMS)
@pytest.mark.parametrize("r, ks, kd, jitter", [(1, 1, 0, True), (777, 32, 8, True), (300, 48, 8, False), (64, 5, 11, True)])
def test_backend_matches_reference(backend, device, r, ks, kd, jitter):
    d = make_depth(r, seed=r).to(device)
    near = torch.full_like(d, 0.1)
    far = 6.0 + torch.rand(r, generator=seeded(1)).to(device)
    args = (d, near, far, ks, kd)
    kw = dict(band=0.06, seed=r, jitter=jitter)
    torch.testing.assert_close(ops.sample_along_rays(*args, **kw, backend=backend),
                               ops.sample_along_rays(*args, **kw, backend="torch"), atol=2e-6, rtol=1e-6)


@pytest.mark.parametrize("backend, device", PARAMS)
def test_backend_fp64_non_contiguous_and_empty(backend, device):
    d = make_depth(100, dtype=torch.float64).to(device)
    d2 = torch.stack([d, d], 1)[:, 0]
    assert not d2.is_contiguous()
    a = ops.sample_along_rays(d2, 0.1, 6.0, 16, 8, seed=2, backend=backend)
    b = ops.sample_along_rays(d, 0.1, 6.0, 16, 8, seed=2, backend="torch")
    assert a.dtype == torch.float64
    torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)
    assert ops.sample_along_rays(d[:0], 0.1, 6.0, 16, 8, backend=backend).shape == (0, 24)
