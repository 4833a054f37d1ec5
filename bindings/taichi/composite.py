"""Taichi SDF compositing as a torch.autograd.Function (gradients to sdf, rgb, beta and
through the returned weights; none to z)."""
from __future__ import annotations

import torch

from ...kernels.taichi import _runtime as rt
from ...kernels.taichi import composite as K


def _c(t: torch.Tensor) -> torch.Tensor:
    return t.detach().contiguous()


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sdf, rgb, z, beta):
        sdf, rgb, z, beta = _c(sdf), _c(rgb), _c(z), _c(beta).reshape(1)
        rt.ensure(sdf.device)
        r, k = sdf.shape
        depth, color = sdf.new_empty(r), sdf.new_empty(r, 3)
        weights, trans = torch.empty_like(sdf), torch.empty_like(sdf)
        if sdf.numel():
            K.forward(sdf.dtype, rt.serial(r * k))(sdf, rgb, z, beta, depth, color, weights, trans)
        ctx.save_for_backward(sdf, rgb, z, beta, weights, trans)
        return depth, color, weights

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_depth, g_color, g_weights):
        sdf, rgb, z, beta, weights, trans = (t.detach() for t in ctx.saved_tensors)  # weights is an output
        gsdf, grgb, gbeta = torch.zeros_like(sdf), torch.zeros_like(rgb), torch.zeros_like(beta)
        if sdf.numel():
            rt.ensure(sdf.device)
            r, k = sdf.shape
            K.backward(sdf.dtype, rt.serial(r * k))(sdf, rgb, z, beta, weights, trans, _c(g_depth), _c(g_color),
                                                   _c(g_weights), gsdf, grgb, gbeta)
        need = ctx.needs_input_grad
        return (gsdf if need[0] else None, grgb if need[1] else None, None,
                gbeta.reshape(()) if need[3] else None)


def composite(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, beta: torch.Tensor):
    """sdf (R, K), rgb (R, K, 3), z (R, K), beta () -> depth (R,), color (R, 3), weights (R, K).
    Same contract as ``plgslam.kernels.reference.composite.composite``."""
    return _Composite.apply(sdf, rgb, z, beta)
