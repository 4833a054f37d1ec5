"""Warp tri-plane sampling as a torch autograd op (see :mod:`plgslam.kernels.warp.triplane`)."""
from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ...kernels.warp import triplane as K


class TriplaneSample(torch.autograd.Function):
    """points (N, 3), features (T, C) -> (N, L*C); gradients to both."""

    @staticmethod
    def forward(ctx, points, features, layout):
        meta = layout.meta(points.device)
        ctx.save_for_backward(points, features, meta)
        return K.forward(points, features, meta)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        want_points, want_features = ctx.needs_input_grad[:2]
        if not (want_points or want_features):
            return None, None, None
        points, features, meta = ctx.saved_tensors
        grad_points, grad_features = K.backward(points, features, meta, grad_out, want_points, want_features)
        return grad_points, grad_features, None


def triplane_sample(points: torch.Tensor, features: torch.Tensor, layout) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.triplane.triplane_sample`."""
    return TriplaneSample.apply(points, features, layout)
