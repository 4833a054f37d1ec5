"""Feature smoothness loss, forward + backward (gradient to the features).

torch-eslam: :func:`eslam_smoothness`, torch slicing of ESLAM's separate (1, C, H, W)
planes; torch-ref / warp / taichi: ``plgslam.ops.smoothness_loss`` over the packed (T, C)
buffer. Regions: a random square of side 32 texels on every plane, or the whole planes.
"""
from __future__ import annotations

import torch

from plgslam.kernels.reference.smoothness import random_regions

from . import harness as H

OP = "smoothness"


def sizes(s: H.Settings) -> list[tuple[str, str, int | None]]:
    """(case name, layout name, region side or None for whole planes)."""
    if s.tiny:
        return [("tiny region 3", "tiny", 3), ("tiny whole", "tiny", None)]
    out = [("region 32", "default", 32), ("whole planes", "default", None)]
    if s.cuda or not s.quick:
        out += [("region 32 @512", "stress", 32), ("whole planes @512", "stress", None)]
    return out


LAYOUTS = {"default": H.default_layout, "stress": H.stress_layout, "tiny": H.tiny_layout}


def whole_regions(layout) -> torch.Tensor:
    """(P, 4) regions covering every plane: [0, 0, H - 1, W - 1]."""
    return torch.tensor([(0, 0, h - 1, w - 1) for h, w in layout.plane_shapes], dtype=torch.int64)


def eslam_smoothness(regions: list, *planes: torch.Tensor) -> torch.Tensor:
    """regions: P python tuples (r0, c0, h, w); planes: P (1, C, H, W) tensors -> () loss,
    the same value as :func:`plgslam.kernels.reference.smoothness.smoothness_loss`."""
    total, count = 0.0, 0
    for (r0, c0, h, w), p in zip(regions, planes):
        if h == 0 or w == 0:
            continue
        win = p[0, :, r0:r0 + h + 1, c0:c0 + w + 1]
        total = total + (win[:, 1:, :w] - win[:, :-1, :w]).pow(2).sum() + (win[:, :h, 1:] - win[:, :h, :-1]).pow(2).sum()
        count += h * w
    return total / max(count, 1)


def build_inputs(layout, side: int | None, device, n_sets: int = 3, seed: int = 0) -> list[dict]:
    """Input sets: features (T, C) leaf, the same as ESLAM (1, C, H, W) leaves, regions (P, 4)
    (random squares of ``side``, or whole planes) also as python tuples."""
    sets = []
    for i in range(n_sets):
        g = torch.Generator().manual_seed(seed * 1000 + 300 + i)
        feats = layout.init_features(std=0.1, generator=g).to(device).requires_grad_()
        regions = whole_regions(layout) if side is None else random_regions(layout, side, generator=g)
        sets.append({"features": feats, "planes": [q for lv in H.planes_nchw(feats, layout) for q in lv],
                     "regions": regions, "region_list": [tuple(r) for r in regions.tolist()]})
    return sets


def min_bytes(layout, regions: torch.Tensor, itemsize: int = 4) -> float:
    """The (h+1)(w+1) window of each plane read in forward and in backward, and the dense
    (T, C) gradient written once."""
    win = sum((h + 1) * (w + 1) for _, _, h, w in regions.tolist() if h and w)
    return itemsize * layout.channels * (layout.num_texels + 2 * win)


def impls(layout, s: H.Settings) -> dict:
    def eslam_with(loss_fn):
        def fn(x):
            loss = loss_fn(x["region_list"], *x["planes"])
            return (loss, *torch.autograd.grad(loss, x["planes"]))
        return fn

    def via_ops(backend):
        loss_fn = H.backend_op("smoothness_loss", backend, s)

        def fn(x):
            loss = loss_fn(x["features"], layout, x["regions"])
            return (loss, *torch.autograd.grad(loss, [x["features"]]))
        return fn

    return H.implementations("smoothness_loss", s, eslam_with(eslam_smoothness), via_ops("torch"), via_ops,
                             eslam_fn=(eslam_smoothness, eslam_with))


def run(s: H.Settings) -> list[dict]:
    rows = []
    for case, lname, side in H.select(sizes(s), s):
        layout = LAYOUTS[lname]()
        inputs = build_inputs(layout, side, s.device, s.n_sets, s.seed)

        def pack(res, nl=layout.num_levels):  # (loss, 3L plane grads) -> (loss, g_features)
            return res[0], H.pack_nchw([res[1 + 3 * l:4 + 3 * l] for l in range(nl)])

        params = {"layout": lname, "region": side or "whole", "resolutions": layout.resolutions,
                  "channels": layout.channels, "texels": layout.num_texels}
        rows += H.run_case(OP, case, params, impls(layout, s), inputs, s, min_bytes(layout, inputs[0]["regions"]),
                           None, canon={H.BASELINE: pack, "torch-compile": pack},
                           compare=(H.BASELINE, "torch-compile", "warp", "taichi"))
        del inputs
    return rows
