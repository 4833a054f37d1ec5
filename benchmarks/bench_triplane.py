"""Tri-plane sampling, forward + backward (gradients to features and points).

torch-eslam: one ``F.grid_sample`` per plane and level over (1, C, H, W) planes
(:func:`plgslam.kernels.reference.triplane.triplane_sample_grid_sample`);
torch-ref / warp / taichi: ``plgslam.ops.triplane_sample`` over the packed (T, C) buffer.
"""
from __future__ import annotations

import torch

from plgslam.kernels.reference.triplane import triplane_sample_grid_sample

from . import harness as H

OP = "triplane"


def sizes(s: H.Settings) -> list[tuple[str, int, int, str]]:
    """(case name, rays, samples per ray, layout name) for these settings."""
    if s.tiny:
        return [("tiny 64x8", 64, 8, "tiny")]
    out = [("tracking 2000x40", 2000, 40, "default"), ("mapping 4000x40", 4000, 40, "default")]
    if s.cuda or not s.quick:
        out += [("large 16384x48", 16384, 48, "default")]
    if s.cuda:
        out += [("1M 25000x40", 25000, 40, "default")]
    if s.cuda or not s.quick:
        out += [("mapping 4000x40 @512", 4000, 40, "stress")]
    if s.cuda:
        out += [("1M 25000x40 @512", 25000, 40, "stress")]
    return out


LAYOUTS = {"default": H.default_layout, "stress": H.stress_layout, "tiny": H.tiny_layout}


def build_inputs(n_rays: int, n_samples: int, layout, device, n_sets: int = 3, seed: int = 0) -> list[dict]:
    """Input sets: points (N, 3) and features (T, C) as leaves, the same features as ESLAM
    (1, C, H, W) planes, and grad_out (N, L*C); N = n_rays * n_samples."""
    sets = []
    for i in range(n_sets):
        g = torch.Generator().manual_seed(seed * 1000 + i)
        pts = H.ray_points(n_rays, n_samples, g).to(device).requires_grad_()
        feats = layout.init_features(std=0.1, generator=g).to(device).requires_grad_()
        grad = torch.randn(pts.shape[0], layout.out_channels, generator=g).to(device)
        sets.append({"points": pts, "features": feats, "planes": H.planes_nchw(feats, layout), "grad": grad})
    return sets


def min_bytes(n: int, layout, itemsize: int = 4) -> float:
    """Compulsory traffic of forward + backward: out written and grad_out read (N L C each),
    features read twice and their gradient written (T C each), points read twice and their
    gradient written (3 N each)."""
    return itemsize * (2 * n * layout.out_channels + 3 * layout.num_texels * layout.channels + 9 * n)


def flops(n: int, layout) -> float:
    """~26 flops per (point, plane, channel): bilerp 8 forward, 8 to features, 10 to points."""
    return 26.0 * n * layout.num_planes * layout.channels


def impls(layout, s: H.Settings) -> dict:
    def eslam_with(sample):
        def fn(x):
            flat = [q for lv in x["planes"] for q in lv]
            out = sample(x["points"], *flat)
            g = torch.autograd.grad(out, [x["points"], *flat], x["grad"])
            return (out, g[0], *g[1:])
        return fn

    def eslam_sample(points, *flat):
        return triplane_sample_grid_sample(points, [flat[3 * l:3 * l + 3] for l in range(layout.num_levels)], layout)

    def via_ops(backend):
        sample = H.backend_op("triplane_sample", backend, s)

        def fn(x):
            out = sample(x["points"], x["features"], layout)
            return (out, *torch.autograd.grad(out, [x["points"], x["features"]], x["grad"]))
        return fn

    return H.implementations("triplane_sample", s, eslam_with(eslam_sample), via_ops("torch"), via_ops,
                             eslam_fn=(eslam_sample, eslam_with))


def run(s: H.Settings) -> list[dict]:
    rows = []
    for case, r, k, lname in H.select(sizes(s), s):
        layout = LAYOUTS[lname]()
        n = r * k
        inputs = build_inputs(r, k, layout, s.device, s.n_sets, s.seed)
        nl = layout.num_levels

        def pack(res, nl=nl):  # eslam's (out, g_points, 3L plane grads) -> (out, g_points, g_features)
            return res[0], res[1], H.pack_nchw([res[2 + 3 * l:5 + 3 * l] for l in range(nl)])

        params = {"rays": r, "samples": k, "points": n, "layout": lname,
                  "resolutions": layout.resolutions, "channels": layout.channels, "texels": layout.num_texels}
        rows += H.run_case(OP, case, params, impls(layout, s), inputs, s, min_bytes(n, layout), flops(n, layout),
                           canon={H.BASELINE: pack, "torch-compile": pack},
                           compare=(H.BASELINE, "torch-compile", "warp", "taichi"))
        del inputs
    return rows
