"""Taichi smoothness loss as a torch.autograd.Function (gradient to the features)."""
from __future__ import annotations

import torch

from ...kernels.taichi import _runtime as rt
from ...kernels.taichi import smoothness as K
from ...kernels.transfer import upload


def _tables(layout, regions: torch.Tensor, device):
    """(P, 6) [offset, W, r0, c0, h, w] and the forward and window prefix counts (P + 1,)
    on ``device`` (one copy), with the texel and window-item totals."""
    rows, fwd, win = [], [0], [0]
    for p, (r0, c0, h, w) in enumerate(regions.tolist()):
        if h == 0 or w == 0:
            h = w = 0
        rows += [layout.offsets[p], layout.plane_shapes[p][1], r0, c0, h, w]
        fwd.append(fwd[-1] + h * w)
        win.append(win[-1] + ((h + 1) * (w + 1) if h else 0))
    buf = upload(rows + fwd + win, torch.int32, device)
    n = len(rows)
    return buf[:n].view(-1, 6), buf[n:n + len(fwd)], buf[n + len(fwd):], fwd[-1], win[-1]


class _Smoothness(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, layout, regions):
        feats = features.detach().contiguous()
        rt.ensure(feats.device)
        table, fwd, win, count, n_win = _tables(layout, regions, feats.device)
        total = torch.zeros(1, dtype=torch.float64, device=feats.device)
        if count:
            K.forward(feats.dtype, rt.serial(count * feats.shape[1]))(feats, table, fwd, count, total)
        ctx.save_for_backward(feats, table, win)
        ctx.count, ctx.n_win = count, n_win
        return (total / max(count, 1)).to(feats.dtype).reshape(())

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_loss):
        feats, table, win = ctx.saved_tensors
        gfeat = torch.zeros_like(feats)
        if ctx.count:
            rt.ensure(feats.device)
            K.backward(feats.dtype, rt.serial(ctx.n_win * feats.shape[1]))(
                feats, table, win, ctx.n_win, grad_loss.detach().reshape(1).contiguous(), ctx.count, gfeat)
        return gfeat, None, None


def smoothness_loss(features: torch.Tensor, layout, regions: torch.Tensor) -> torch.Tensor:
    """features (T, C), regions (P, 4) int64 [r0, c0, h, w] on the CPU -> () loss.
    Same contract as ``plgslam.kernels.reference.smoothness.smoothness_loss``."""
    return _Smoothness.apply(features, layout, regions)
