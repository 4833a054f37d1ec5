"""Taichi fused render-loss as a torch autograd op (see :mod:`plgslam.kernels.taichi.render_loss`)."""
from __future__ import annotations

import torch

from ...kernels.taichi import _runtime as rt
from ...kernels.taichi import render_loss as K
from ..render_loss_function import RenderLoss


def _c(t: torch.Tensor) -> torch.Tensor:
    return t.detach().contiguous()


class _Kernels:
    """The launches in the form :class:`RenderLoss` calls them."""

    @staticmethod
    def forward(sdf, rgb, z, beta, color, depth, mask, truncation):
        sdf, rgb, z, color, depth = _c(sdf), _c(rgb), _c(z), _c(color), _c(depth)
        r, k = sdf.shape
        depth_r, color_r, trans, partial = sdf.new_empty(r), sdf.new_empty(r, 3), torch.empty_like(sdf), \
            sdf.new_empty(r, 10)
        if sdf.numel():
            rt.ensure(sdf.device)
            K.forward(sdf.dtype, rt.serial(r * k))(sdf, rgb, z, _c(beta).reshape(1), color, depth,
                                                   _c(mask).to(torch.uint8), float(truncation), depth_r, color_r,
                                                   trans, partial)
        return depth_r, color_r, trans, partial.sum(0)

    @staticmethod
    def backward(sdf, rgb, z, beta, color, depth, mask, truncation, depth_r, color_r, trans, coef,
                 grad_depth, grad_color):
        gsdf, grgb, gbeta = torch.zeros_like(sdf), torch.zeros_like(rgb), sdf.new_zeros(1)
        if sdf.numel():
            rt.ensure(sdf.device)
            r, k = sdf.shape
            K.backward(sdf.dtype, rt.serial(r * k))(_c(sdf), _c(rgb), _c(z), _c(beta).reshape(1), _c(color),
                                                    _c(depth), _c(mask).to(torch.uint8), float(truncation),
                                                    _c(depth_r), _c(color_r), _c(trans), _c(coef), _c(grad_depth),
                                                    _c(grad_color), gsdf, grgb, gbeta)
        return gsdf, grgb, gbeta.reshape(())


def render_loss(sdf, rgb, z, beta, color, depth, mask, truncation, weights):
    """Same contract as :func:`plgslam.kernels.reference.render_loss.render_loss`."""
    return RenderLoss.apply(_Kernels, sdf, rgb, z, beta, color, depth, mask, truncation, weights)
