"""Warp tri-plane smoothness loss as a torch autograd op (see :mod:`plgslam.kernels.warp.smoothness`)."""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ...kernels.warp import smoothness as K


class SmoothnessLoss(torch.autograd.Function):
    """features (T, C), regions (P, 4) -> () loss; gradient to features."""

    @staticmethod
    def forward(ctx, features, layout, regions):
        widths = [w for _, w in layout.plane_shapes]
        table, count = K.region_table(layout.offsets, widths, regions, features.device)
        ctx.save_for_backward(features, table)
        ctx.count = count
        return K.forward(features, table, count)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_loss):
        if not ctx.needs_input_grad[0]:
            return None, None, None
        features, table = ctx.saved_tensors
        return K.backward(features, table, ctx.count, grad_loss), None, None


def smoothness_loss(features: torch.Tensor, layout, regions: torch.Tensor) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.smoothness.smoothness_loss`."""
    return SmoothnessLoss.apply(features, layout, regions)
