"""The fused render-loss's autograd op, shared by the Warp and Taichi bindings: the kernel module
it is given provides ``forward(sdf, rgb, z, beta, color, depth, mask, truncation) -> (depth (R,),
color (R, 3), trans (R, K), sums (10,))`` and ``backward(..., depth_r, color_r, trans, coef,
grad_depth, grad_color) -> (grad_sdf, grad_rgb, grad_beta ())``."""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable


class RenderLoss(torch.autograd.Function):
    """(kernels, sdf, rgb, z, beta, color, depth, mask, truncation, weights) -> loss (), parts (5,),
    depth (R,), color (R, 3)."""

    @staticmethod
    def forward(ctx, kernels, sdf, rgb, z, beta, color, depth, mask, truncation, weights):
        depth_r, color_r, trans, sums = kernels.forward(sdf, rgb, z, beta, color, depth, mask, truncation)
        counts = sums[5:].clamp_min(1)
        parts = sums[:5] / counts
        ctx.save_for_backward(sdf, rgb, z, beta, color, depth, mask, depth_r, color_r, trans, counts, weights)
        ctx.kernels, ctx.truncation = kernels, truncation
        ctx.mark_non_differentiable(parts)
        ctx.set_materialize_grads(False)
        return (parts * weights).sum(), parts, depth_r, color_r

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_loss, _grad_parts, grad_depth, grad_color):
        want_sdf, want_rgb, _, want_beta = ctx.needs_input_grad[1:5]
        if not (want_sdf or want_rgb or want_beta):
            return (None,) * 10
        sdf, rgb, z, beta, color, depth, mask, depth_r, color_r, trans, counts, weights = ctx.saved_tensors
        coef = weights / counts * (grad_loss if grad_loss is not None else 0.0)
        grad_depth = sdf.new_zeros(sdf.shape[0]) if grad_depth is None else grad_depth
        grad_color = sdf.new_zeros(sdf.shape[0], 3) if grad_color is None else grad_color
        grad_sdf, grad_rgb, grad_beta = ctx.kernels.backward(sdf, rgb, z, beta, color, depth, mask, ctx.truncation,
                                                             depth_r, color_r, trans, coef, grad_depth, grad_color)
        return (None, grad_sdf if want_sdf else None, grad_rgb if want_rgb else None, None,
                grad_beta.reshape(beta.shape) if want_beta else None, None, None, None, None, None)
