"""SDF-to-density compositing, forward + backward (gradients to sdf, rgb and beta).

torch-eslam: alpha then ``cumprod`` transmittance
(:func:`plgslam.kernels.reference.composite.composite_cumprod`); torch-ref / warp / taichi:
``plgslam.ops.composite``. Only depth and colour are differentiated (weights not asked).
"""
from __future__ import annotations

import torch

from plgslam.kernels.reference.composite import composite_cumprod

from . import harness as H

OP = "composite"


def sizes(s: H.Settings) -> list[tuple[str, int, int]]:
    """(case name, rays, samples per ray)."""
    if s.tiny:
        return [("tiny 16x8", 16, 8)]
    out = [("tracking 2000x40", 2000, 40), ("mapping 4000x40", 4000, 40)]
    if s.cuda or not s.quick:
        out += [("large 16384x48", 16384, 48)]
    return out


def build_inputs(n_rays: int, n_samples: int, device, n_sets: int = 3, seed: int = 0) -> list[dict]:
    """Input sets: sorted z (R, K) in [0.1, 6] m, sdf (R, K) = (d - z) / 0.1 clipped to
    [-1, 1] plus noise for a surface depth d per ray, rgb (R, K, 3), beta () = 0.1, and
    the gradients of depth (R,) and colour (R, 3). sdf, rgb and beta are leaves."""
    sets = []
    for i in range(n_sets):
        g = torch.Generator().manual_seed(seed * 1000 + 100 + i)
        z = (0.1 + 5.9 * torch.rand(n_rays, n_samples, generator=g)).sort(-1).values
        d = 0.3 + 4.7 * torch.rand(n_rays, 1, generator=g)
        sdf = ((d - z) / 0.1).clamp(-1, 1) + 0.05 * torch.randn(n_rays, n_samples, generator=g)
        x = {"sdf": sdf, "rgb": torch.rand(n_rays, n_samples, 3, generator=g), "z": z,
             "beta": torch.tensor(0.1), "g_depth": torch.randn(n_rays, generator=g),
             "g_color": torch.randn(n_rays, 3, generator=g)}
        x = {k: v.to(device) for k, v in x.items()}
        for k in ("sdf", "rgb", "beta"):
            x[k].requires_grad_()
        sets.append(x)
    return sets


def min_bytes(r: int, k: int, itemsize: int = 4) -> float:
    """sdf, z, rgb read in forward and again in backward (5 RK each), depth + colour written
    and their gradients read (4 R each), grad sdf and grad rgb written (4 RK)."""
    return itemsize * (14 * r * k + 8 * r)


def flops(r: int, k: int) -> float:
    """~40 flops per sample forward + backward (sigmoid, exp, scan, products)."""
    return 40.0 * r * k


def impls(s: H.Settings) -> dict:
    def eslam_with(comp):
        def fn(x):
            depth, color, _ = comp(x["sdf"], x["rgb"], x["z"], x["beta"])
            g = torch.autograd.grad((depth, color), [x["sdf"], x["rgb"], x["beta"]], (x["g_depth"], x["g_color"]))
            return (depth, color, *g)
        return fn

    def via_ops(backend):
        comp = H.backend_op("composite", backend, s)

        def fn(x):
            depth, color = comp(x["sdf"], x["rgb"], x["z"], x["beta"])[:2]
            g = torch.autograd.grad((depth, color), [x["sdf"], x["rgb"], x["beta"]], (x["g_depth"], x["g_color"]))
            return (depth, color, *g)
        return fn

    return H.implementations("composite", s, eslam_with(composite_cumprod), via_ops("torch"), via_ops,
                             eslam_fn=(composite_cumprod, eslam_with))


def run(s: H.Settings) -> list[dict]:
    rows = []
    for case, r, k in H.select(sizes(s), s):
        inputs = build_inputs(r, k, s.device, s.n_sets, s.seed)
        rows += H.run_case(OP, case, {"rays": r, "samples": k}, impls(s), inputs, s, min_bytes(r, k), flops(r, k),
                           compare=(H.BASELINE, "torch-compile", "warp", "taichi"))
    return rows
