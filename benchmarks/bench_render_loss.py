"""The fused render-loss, forward + backward (gradients to sdf, rgb and beta through the loss and
the rendered depth and colour, as local BA's warping terms use them).

torch-eslam: ``cumprod`` compositing then the five loss terms in torch; torch-ref: the pure-torch
code the fused op replaces (:func:`plgslam.kernels.reference.render_loss.render_loss`: compositing
and the terms as separate torch ops); warp: ``plgslam.ops.render_loss``, one kernel per direction.
"""
from __future__ import annotations

import torch

from plgslam.kernels.reference.composite import composite_cumprod
from plgslam.kernels.reference.render_loss import loss_terms

from . import harness as H
from .bench_composite import build_inputs as composite_inputs
from .bench_composite import sizes

OP = "render_loss"
TRUNCATION = 0.1
WEIGHTS = (1.0, 0.1, 5.0, 200.0, 10.0)


def build_inputs(n_rays: int, n_samples: int, device, n_sets: int = 3, seed: int = 0) -> list[dict]:
    """The compositing inputs of :mod:`.bench_composite` plus the observations: colour (R, 3), depth
    (R,) near the rendered surface (a tenth missing), the mask (R,) (nine tenths) and the weights."""
    sets = composite_inputs(n_rays, n_samples, device, n_sets, seed)
    for i, x in enumerate(sets):
        g = torch.Generator().manual_seed(seed * 1000 + 500 + i)
        surface = x["z"].detach().cpu()[torch.arange(n_rays), (x["sdf"].detach().cpu() > 0).sum(-1).clamp(max=n_samples - 1)]
        depth = torch.where(torch.rand(n_rays, generator=g) < 0.1, torch.zeros(n_rays), surface)
        x.update(color=torch.rand(n_rays, 3, generator=g).to(device), depth=depth.to(device),
                 mask=(torch.rand(n_rays, generator=g) < 0.9).to(device),
                 weights=torch.tensor(WEIGHTS, device=device))
    return sets


def min_bytes(r: int, k: int, itemsize: int = 4) -> float:
    """sdf, z, rgb read in forward and backward (10 RK), T_k written and read (2 RK), grad sdf and
    grad rgb written (4 RK); per ray the observations, depth and colour, their gradients (~16 R)."""
    return itemsize * (16 * r * k + 16 * r)


def flops(r: int, k: int) -> float:
    """~60 flops per sample forward + backward (compositing and the SDF terms)."""
    return 60.0 * r * k


def _grads(x, loss, d, c):
    return torch.autograd.grad(loss + (d * x["g_depth"]).sum() + (c * x["g_color"]).sum(),
                               [x["sdf"], x["rgb"], x["beta"]])


def impls(s: H.Settings) -> dict:
    def eslam(x):
        d, c, _ = composite_cumprod(x["sdf"], x["rgb"], x["z"], x["beta"])
        loss = (loss_terms(d, c, x["sdf"], x["z"], x["color"], x["depth"], x["mask"], TRUNCATION) * x["weights"]).sum()
        return (loss.detach(), d.detach(), c.detach(), *_grads(x, loss, d, c))

    def via_ops(backend):
        op = H.backend_op(OP, backend, s)

        def fn(x):
            loss, _, d, c = op(x["sdf"], x["rgb"], x["z"], x["beta"], x["color"], x["depth"], x["mask"],
                               TRUNCATION, x["weights"])
            return (loss.detach(), d.detach(), c.detach(), *_grads(x, loss, d, c))
        return fn

    return H.implementations(OP, s, eslam, via_ops("torch"), via_ops)


def run(s: H.Settings) -> list[dict]:
    rows = []
    for case, r, k in H.select(sizes(s), s):
        inputs = build_inputs(r, k, s.device, s.n_sets, s.seed)
        rows += H.run_case(OP, case, {"rays": r, "samples": k}, impls(s), inputs, s, min_bytes(r, k), flops(r, k),
                           compare=(H.BASELINE, "warp", "taichi"))
    return rows
