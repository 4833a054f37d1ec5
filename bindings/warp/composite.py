"""Warp SDF-to-density compositing as a torch autograd op (see :mod:`plgslam.kernels.warp.composite`)."""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ...kernels.warp import composite as K


class Composite(torch.autograd.Function):
    """sdf (R,K), rgb (R,K,3), z (R,K), beta () -> depth (R,), color (R,3), weights (R,K)."""

    @staticmethod
    def forward(ctx, sdf, rgb, z, beta):
        depth, color, weights, trans = K.forward(sdf, rgb, z, beta)
        ctx.save_for_backward(sdf, rgb, z, beta, weights, trans)
        ctx.set_materialize_grads(False)
        return depth, color, weights

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_depth, grad_color, grad_weights):
        want_sdf, want_rgb, _, want_beta = ctx.needs_input_grad
        if not (want_sdf or want_rgb or want_beta):
            return None, None, None, None
        sdf, rgb, z, beta, weights, trans = ctx.saved_tensors
        if grad_depth is None:
            grad_depth = sdf.new_zeros(sdf.shape[0])
        if grad_color is None:
            grad_color = sdf.new_zeros(sdf.shape[0], 3)
        grad_sdf, grad_rgb, grad_beta = K.backward(sdf, rgb, z, beta, weights, trans,
                                                   grad_depth, grad_color, grad_weights)
        return (grad_sdf if want_sdf else None, grad_rgb if want_rgb else None, None,
                grad_beta.reshape(beta.shape) if want_beta else None)


def composite(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, beta: torch.Tensor):
    """Same contract as :func:`plgslam.kernels.reference.composite.composite`."""
    return Composite.apply(sdf, rgb, z, beta)
