"""Taichi-specific behaviour: lazy quiet init, arch rules, default_fp independence, the
launcher's fast path and re-binding, and the CUDA kernel variant run on the CPU."""
import os
import subprocess
import sys

import pytest
import torch
from _common import seeded

from plgslam import ops

pytest.importorskip("taichi")
pytest.importorskip("dill")

from plgslam.kernels.reference.triplane import triplane_sample as ref_sample  # noqa: E402


def _run(code: str) -> str:
    # pinned to the CPU arch: on a GPU machine Taichi would otherwise start on CUDA
    env = dict(os.environ, PLGSLAM_TAICHI_ARCH="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_lazy_quiet_init_and_reinit_rebinds():
    out = _run(
        "import torch; from plgslam import ops; import plgslam.bindings.taichi.triplane\n"
        "from taichi.lang import impl\n"
        "print('prog', impl.get_runtime().prog is None)\n"
        "L = ops.PlaneLayout(((3, 3, 3),), 2); f = L.init_features(); p = torch.rand(5, 3)\n"
        "a = ops.triplane_sample(p, f, L, backend='taichi')\n"
        "from plgslam.kernels.taichi import _runtime as rt; print('arch', rt._State.arch)\n"
        "import taichi as ti; ti.init(arch=ti.cpu)  # someone resets Taichi: launchers must re-bind\n"
        "b = ops.triplane_sample(p, f, L, backend='taichi'); c = ops.triplane_sample(p, f, L, backend='taichi')\n"
        "print('same', torch.allclose(a, b, atol=1e-6) and torch.equal(b, c))  # user init: fast math on\n")
    lines = out.split("\n")
    assert "prog True" in lines and "same True" in lines
    assert out.find("[Taichi]") > out.index("arch cpu"), out  # silent until the user's own ti.init


def test_foreign_default_fp64_keeps_fp32_fp32_and_fp64_exact():
    """Kernels type every literal, so a process-wide default_fp=f64 changes nothing."""
    out = _run(
        "import torch, taichi as ti; ti.init(arch=ti.cpu, default_fp=ti.f64)\n"
        "from plgslam import ops\n"
        "from plgslam.kernels.reference.composite import composite as ref\n"
        "g = torch.Generator().manual_seed(0)\n"
        "sdf = torch.randn(6, 9, generator=g, dtype=torch.float64); rgb = torch.rand(6, 9, 3, generator=g, dtype=torch.float64)\n"
        "z = torch.sort(torch.rand(6, 9, generator=g, dtype=torch.float64), -1).values; b = torch.tensor(0.3, dtype=torch.float64)\n"
        "d32 = ops.composite(sdf.float(), rgb.float(), z.float(), b.float(), backend='taichi')[0]\n"
        "print('f32', d32.dtype == torch.float32, float((d32 - ref(sdf.float(), rgb.float(), z.float(), b.float())[0]).abs().max()) < 1e-6)\n"
        "args = (sdf.requires_grad_(), rgb.requires_grad_(), b.requires_grad_())\n"
        "print('gc', torch.autograd.gradcheck(lambda s, c, bb: ops.composite(s, c, z, bb, backend='taichi'), args))\n")
    assert "f32 True True" in out and "gc True" in out


def test_arch_rules(monkeypatch):
    from plgslam.kernels.taichi import _runtime as rt
    monkeypatch.setenv("PLGSLAM_TAICHI_ARCH", "vulkan")
    with pytest.raises(RuntimeError, match="PLGSLAM_TAICHI_ARCH"):
        rt._wanted_arch(torch.device("cpu"))
    monkeypatch.setenv("PLGSLAM_TAICHI_ARCH", "cpu")
    assert rt._wanted_arch(torch.device("cuda")) == "cpu"
    rt.ensure(torch.device("cpu"))
    if rt._State.arch == "cpu":
        with pytest.raises(RuntimeError, match="process-wide"):
            rt.ensure(torch.device("cuda", 0))
    else:
        with pytest.raises(RuntimeError, match="cuda:0 only"):
            rt.ensure(torch.device("cuda", 1))


def test_no_grad_side_channel_and_launcher_checks():
    from plgslam.kernels.taichi import _runtime as rt
    from plgslam.kernels.taichi import triplane as K
    layout = ops.PlaneLayout(((4, 3, 5),), 2)
    f = layout.init_features().requires_grad_()
    p = torch.rand(7, 3).requires_grad_()
    ops.triplane_sample(p, f, layout, backend="taichi")
    assert p.grad is None and f.grad is None  # Taichi did not allocate .grad behind our back
    rt.ensure(p.device)
    k = K.forward(torch.float32, 1, 2, rt.is_cpu(), False)
    out = torch.empty(7, 2)
    k(p.detach(), f.detach(), layout.meta("cpu"), out)
    assert k._bound == rt._State.generation  # the fast path is bound
    with pytest.raises(TypeError, match="contiguous"):
        k(p.detach().double(), f.detach(), layout.meta("cpu"), out)


@pytest.mark.parametrize("per_point, serial", [(False, False), (False, True), (True, False)])
def test_triplane_variants_match_reference(per_point, serial):
    """The (point, channel) variant is what CUDA runs: check it here on the CPU too."""
    from plgslam.kernels.taichi import _runtime as rt
    from plgslam.kernels.taichi import triplane as K
    g = seeded(4)
    layout = ops.PlaneLayout(((5, 4, 3), (9, 7, 6)), 3)
    f = torch.randn(layout.num_texels, 3, generator=g, dtype=torch.float64)
    p = torch.rand(300, 3, generator=g, dtype=torch.float64) * 1.1 - 0.05
    gout = torch.randn(300, 6, generator=g, dtype=torch.float64)
    rt.ensure(p.device)
    meta = layout.meta("cpu")
    out = torch.empty(300, 6, dtype=torch.float64)
    K.forward(torch.float64, 2, 3, per_point, serial)(p, f, meta, out)
    gf, gp = torch.zeros_like(f), torch.zeros_like(p)
    K.backward(torch.float64, 2, 3, per_point, serial, True, True)(p, f, meta, gout, gf, gp)
    pr, fr = p.clone().requires_grad_(), f.clone().requires_grad_()
    want = ref_sample(pr, fr, layout)
    want.backward(gout)
    torch.testing.assert_close(out, want.detach(), atol=1e-12, rtol=0)
    torch.testing.assert_close(gf, fr.grad, atol=1e-12, rtol=0)
    torch.testing.assert_close(gp, pr.grad, atol=1e-10, rtol=0)


def test_serial_and_parallel_agree(monkeypatch):
    from plgslam.kernels.taichi import _runtime as rt
    d = 0.5 + 4 * torch.rand(3000, generator=seeded(2))
    d[::7] = 0
    outs = []
    for below in (0, 10 ** 9):
        monkeypatch.setattr(rt, "SERIAL_BELOW", below)
        outs.append(ops.sample_along_rays(d, 0.1, 6.0, 16, 8, seed=3, backend="taichi"))
    assert torch.equal(outs[0], outs[1])


def test_hash_constants_match_reference():
    from plgslam.kernels.reference import raysample as ref
    from plgslam.kernels.taichi import raysample as K
    assert K.HASH_MUL == ref.HASH_MUL
