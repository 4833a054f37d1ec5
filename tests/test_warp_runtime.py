"""Warp backend specifics: lazy and quiet start-up, the kernel cache, gradient plumbing."""
import os
import subprocess
import sys

import pytest
import torch
from _common import DEVICES, seeded

from plgslam import ops

pytestmark = pytest.mark.skipif("warp" not in ops.available_backends(), reason="warp-lang is not installed")


def _run(code: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env={**os.environ, **(env or {})})


@pytest.mark.slow
def test_import_does_not_initialise_warp_and_first_call_is_quiet(tmp_path):
    code = ("import torch, warp; from warp._src import context; "
            "from plgslam.bindings.warp import triplane, composite, raysample, smoothness; "
            "print(context.runtime is None); "
            "from plgslam import ops; L = ops.PlaneLayout(((3, 3, 3),), 2); "
            "ops.triplane_sample(torch.rand(4, 3), L.init_features(), L, backend='warp'); "
            "print(context.runtime is not None)")
    out = _run(code, env={"WARP_CACHE_PATH": str(tmp_path)})
    assert out.stdout.split() == ["True", "True"]
    assert out.stderr == ""  # no Warp banner, no compile messages, no 'no CUDA driver' line


def test_kernel_cache_follows_warp_cache_path_and_first_launches_are_timed(tmp_path):
    code = ("import torch; from plgslam import ops; from plgslam.kernels.warp import _runtime as R; "
            "d = torch.rand(8); ops.sample_along_rays(d, 0.1, 2.0, 4, 2, backend='warp'); "
            "print(R.cache_dir()); print(sorted(R.COMPILE_SECONDS.items()))")
    out = _run(code, env={"WARP_CACHE_PATH": str(tmp_path)}).stdout.splitlines()
    assert out[0].startswith(os.path.realpath(tmp_path))
    assert any(name.startswith("wp_") for name in os.listdir(out[0]))  # compiled modules landed there
    assert "sample_along_rays_float32" in out[1]


@pytest.mark.parametrize("device", DEVICES)
def test_triplane_expanded_grad_and_partial_needs(device):
    layout = ops.PlaneLayout(((5, 4, 3), (9, 7, 6)), 4)
    g = seeded(0)
    feats = torch.randn(layout.num_texels, 4, generator=g).to(device)
    pts = torch.rand(50, 3, generator=g).to(device)
    grads = {}
    for b in ("torch", "warp"):
        p, f = pts.clone().requires_grad_(), feats.clone().requires_grad_()
        ops.triplane_sample(p, f, layout, backend=b).sum().backward()  # grad_output has stride 0
        grads[b] = (p.grad, f.grad)
    torch.testing.assert_close(grads["warp"][0], grads["torch"][0], atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(grads["warp"][1], grads["torch"][1], atol=1e-5, rtol=1e-5)
    for which in (0, 1):  # only points, then only features, need a gradient
        p, f = pts.clone().requires_grad_(which == 0), feats.clone().requires_grad_(which == 1)
        ops.triplane_sample(p, f, layout, backend="warp").sum().backward()
        assert (p.grad is not None) == (which == 0) and (f.grad is not None) == (which == 1)
        torch.testing.assert_close((p, f)[which].grad, grads["torch"][which], atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("used", ["depth", "color", "weights"])
def test_composite_gradient_through_one_output(device, used):
    g = seeded(1)
    z = torch.sort(torch.rand(20, 12, generator=g), -1).values.to(device)
    sdf = (torch.randn(20, 12, generator=g)).to(device)
    rgb = torch.rand(20, 12, 3, generator=g).to(device)
    grads = {}
    for b in ("torch", "warp"):
        s, c, beta = sdf.clone().requires_grad_(), rgb.clone().requires_grad_(), torch.tensor(0.3, device=device, requires_grad=True)
        depth, color, weights = ops.composite(s, c, z, beta, return_weights=True, backend=b)
        {"depth": depth, "color": color, "weights": weights}[used].square().sum().backward()
        grads[b] = [torch.zeros_like(t) if t.grad is None else t.grad for t in (s, c, beta)]  # None: no path
    for a, r in zip(grads["warp"], grads["torch"]):
        torch.testing.assert_close(a, r, atol=1e-5, rtol=1e-5)


def test_gradients_do_not_alias_the_upstream_gradient():
    layout = ops.PlaneLayout(((4, 4, 4),), 2)
    f = layout.init_features().requires_grad_()
    p = torch.rand(10, 3, requires_grad=True)
    out = ops.triplane_sample(p, f, layout, backend="warp")
    gout = torch.ones_like(out)
    gp, gf = torch.autograd.grad(out, (p, f), gout)
    assert gp.data_ptr() != gout.data_ptr() and gf.data_ptr() != gout.data_ptr()
    assert (gout == 1).all()


def _sample_both(layout, pts, feats, gout) -> dict:
    """Per backend (torch, warp): the tri-plane samples and the gradients to points and features."""
    res = {}
    for b in ("torch", "warp"):
        p, f = pts.clone().requires_grad_(), feats.clone().requires_grad_()
        out = ops.triplane_sample(p, f, layout, backend=b)
        out.backward(gout)
        res[b] = (out.detach(), p.grad, f.grad)
    return res


@pytest.mark.parametrize("lanes, channels", [(3, 4), (4, 4), (32, 4), (4, 40)])
def test_triplane_cuda_thread_layout_on_cpu(monkeypatch, lanes, channels):
    """The CUDA thread layouts run on the CPU: several forward lanes per point and level, and
    the backward's blocks of 32 lanes (Warp's CPU blocks), 40 channels looping past a block."""
    import warp as wp

    from plgslam.kernels.warp import triplane as K
    monkeypatch.setattr(K, "vector_path", lambda device: False)
    monkeypatch.setattr(K, "lanes_for", lambda channels, device: min(lanes, channels))
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    layout = ops.PlaneLayout(((5, 4, 3), (9, 7, 6)), channels)
    g = seeded(2)
    feats = torch.randn(layout.num_texels, channels, generator=g)
    pts = torch.rand(64, 3, generator=g) * 1.2 - 0.1
    gout = torch.randn(64, layout.out_channels, generator=g)
    res = _sample_both(layout, pts, feats, gout)
    p = pts.clone().requires_grad_()                           # the backward to the points alone
    ops.triplane_sample(p, feats, layout, backend="warp").backward(gout)
    res["warp"] += (p.grad,)
    res["torch"] += (res["torch"][1],)
    assert (res["torch"][1] == 0).all(-1).any()                 # points outside the box too
    for a, r in zip(res["warp"], res["torch"]):
        torch.testing.assert_close(a, r, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("threads, private_bytes", [(3, None), (2, 1)])
def test_triplane_cpu_ranges_in_parallel(monkeypatch, threads, private_bytes):
    """The CPU kernels over channel vectors split the points into ranges launched from host
    threads, each range with its own feature-gradient copy (one range where the copies would
    pass PRIVATE_BYTES); 37 channels (no SIMD-width multiple), points outside the box too."""
    from plgslam.kernels.warp import _runtime as R
    from plgslam.kernels.warp import triplane as K
    monkeypatch.setattr(R, "MIN_RANGE", 16)
    if private_bytes is not None:
        monkeypatch.setattr(K, "PRIVATE_BYTES", private_bytes)
    layout = ops.PlaneLayout(((5, 4, 3), (9, 7, 6)), 37)
    g = seeded(4)
    feats = torch.randn(layout.num_texels, 37, generator=g)
    pts = torch.rand(301, 3, generator=g) * 1.2 - 0.1
    gout = torch.randn(301, layout.out_channels, generator=g)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        spans = R.ranges(301, most=1 + K.PRIVATE_BYTES // (feats.numel() * 4))
        assert len(spans) == (threads if private_bytes is None else 1)
        res = _sample_both(layout, pts, feats, gout)
    finally:
        torch.set_num_threads(before)
    assert (res["torch"][1] == 0).all(-1).any()
    for a, r in zip(res["warp"], res["torch"]):
        torch.testing.assert_close(a, r, atol=1e-4, rtol=1e-5)
