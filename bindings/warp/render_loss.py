"""Warp fused render-loss as a torch autograd op (see :mod:`plgslam.kernels.warp.render_loss`)."""
from __future__ import annotations

from ...kernels.warp import render_loss as K
from ..render_loss_function import RenderLoss


def render_loss(sdf, rgb, z, beta, color, depth, mask, truncation, weights):
    """Same contract as :func:`plgslam.kernels.reference.render_loss.render_loss`."""
    return RenderLoss.apply(K, sdf, rgb, z, beta, color, depth, mask, truncation, weights)
