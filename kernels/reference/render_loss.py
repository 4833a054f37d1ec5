"""The fused render-loss: compositing and the rendering loss terms of PLGSLAM (Sec. 3.5, with
ESLAM's SDF centre/tail split), pure torch.

With the rendered depth :math:`\\hat d` and colour :math:`\\hat c` of :mod:`.composite`, the
observed depth D and colour C, the rays' mask m and the truncation tr, the five terms are means:

.. math::
    L_c = \\langle |\\hat c - C|^2 \\rangle_{m}, \\quad L_d = \\langle (\\hat d - D)^2 \\rangle_{m, D>0},

    L_{fs} = \\langle (s - 1)^2 \\rangle_{z < D - tr}, \\quad
    L_{centre}, L_{tail} = \\langle (s\\,tr - (D - z))^2 \\rangle_{|z - D| \\le 0.4 tr,\\ 0.4 tr < |z - D| \\le tr}

over the samples of the rays with m and D > 0 (a mean over nothing is 0), and the loss is
:math:`\\sum_i w_i L_i`.
"""
from __future__ import annotations

import torch

from .composite import composite

#: the terms, in the order of ``weights`` and ``parts``
TERMS = ("color", "depth", "free_space", "sdf_center", "sdf_tail")


def _mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1)


def loss_terms(depth_r, color_r, sdf, z, color, depth, mask, truncation: float) -> torch.Tensor:
    """(5,) the terms of :data:`TERMS` from rendered depth (R,) and colour (R, 3), SDF and
    sample depths (R, K), observed colour (R, 3) and depth (R,) and the mask (R,) bool."""
    D = depth[:, None]
    ok = mask & (depth > 0)
    near = (z - D).abs()
    front = ok[:, None] & (z < D - truncation)
    centre = ok[:, None] & (near <= 0.4 * truncation)
    tail = ok[:, None] & (near <= truncation) & ~centre
    err = (sdf * truncation - (D - z)).pow(2)
    return torch.stack([_mean((color_r - color).pow(2).sum(-1), mask), _mean((depth_r - depth).pow(2), ok),
                        _mean((sdf - 1).pow(2), front), _mean(err, centre), _mean(err, tail)])


def render_loss(sdf, rgb, z, beta, color, depth, mask, truncation: float, weights):
    """Composite the rays and weigh their loss terms.

    Args:
        sdf: (R, K) SDF in truncation units; rgb: (R, K, 3); z: (R, K) sorted sample depths
            (no gradient); beta: () sharpness.
        color: (R, 3) and depth: (R,) observations (depth 0: missing); mask: (R,) bool, the
            rays whose terms count; truncation: the SDF band (m); weights: (5,) of :data:`TERMS`.
    Returns:
        loss (), parts (5,) (the unweighted terms, no gradient), depth (R,), color (R, 3);
        loss, depth and color differentiable w.r.t. sdf, rgb and beta.
    """
    d, c, _ = composite(sdf, rgb, z, beta)
    parts = loss_terms(d, c, sdf, z.detach(), color, depth, mask, truncation)
    return (parts * weights).sum(), parts.detach(), d, c
