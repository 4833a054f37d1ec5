"""Taichi tri-plane sampling as a torch.autograd.Function (gradients to features and points)."""
from __future__ import annotations

import os

import torch

from ...kernels.taichi import _runtime as rt
from ...kernels.taichi import triplane as K


#: at most this many bytes of per-thread feature-gradient copies on the CPU
PRIVATE_BYTES = 256 * 2 ** 20


def private_blocks(features: torch.Tensor) -> int:
    """Threads of the CPU backward, each with its own copy of the feature gradient (within PRIVATE_BYTES)."""
    per = features.numel() * features.element_size()
    return max(1, min(os.cpu_count() or 1, PRIVATE_BYTES // max(per, 1)))


class _TriplaneSample(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, features, layout):
        pts, feats = points.detach().contiguous(), features.detach().contiguous()
        rt.ensure(pts.device)
        n, levels, c = pts.shape[0], layout.num_levels, layout.channels
        out = torch.empty(n, levels * c, dtype=pts.dtype, device=pts.device)
        meta = layout.meta(pts.device)
        if n:
            K.forward(pts.dtype, levels, c, rt.is_cpu(), rt.serial(n * c * levels))(pts, feats, meta, out)
        ctx.save_for_backward(pts, feats)
        ctx.layout = layout
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        pts, feats = ctx.saved_tensors
        need_p, need_f = ctx.needs_input_grad[:2]
        layout = ctx.layout
        gpts = torch.zeros_like(pts) if need_p else None
        gfeat = torch.zeros_like(feats) if need_f else None
        n, c = pts.shape[0], layout.channels
        if n and need_f and rt.is_cpu() and not rt.serial(n * c * layout.num_levels):
            blocks = private_blocks(feats)
            gpriv = feats.new_zeros(blocks, *feats.shape)
            K.backward_private(pts.dtype, layout.num_levels, c, need_p)(
                pts, feats, layout.meta(pts.device), grad_out.contiguous(), gpriv, gpts if need_p else pts.new_zeros(1, 1))
            torch.sum(gpriv, 0, out=gfeat)
        elif n and (need_p or need_f):
            rt.ensure(pts.device)
            dummy = pts.new_zeros(1, 1)
            K.backward(pts.dtype, layout.num_levels, c, rt.is_cpu(), rt.serial(n * c * layout.num_levels),
                       need_p, need_f)(
                pts, feats, layout.meta(pts.device), grad_out.contiguous(),
                gfeat if need_f else dummy, gpts if need_p else dummy)
        return gpts, gfeat, None


def triplane_sample(points: torch.Tensor, features: torch.Tensor, layout) -> torch.Tensor:
    """Sample all levels and planes at ``points`` (N, 3) from ``features`` (T, C): (N, L*C).
    Same contract as ``plgslam.kernels.reference.triplane.triplane_sample``."""
    return _TriplaneSample.apply(points, features, layout)
