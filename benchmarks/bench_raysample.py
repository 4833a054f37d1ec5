"""Ray sampling (stratified + around the observed depth, sorted), forward only.

torch-eslam: :func:`eslam_sample`, ESLAM's renderer recipe (linspace, masked assignment
of the rays with / without depth, sort, then ``torch.rand`` perturbation between
midpoints); torch-ref / warp / taichi: ``plgslam.ops.sample_along_rays`` (hash jitter).
The ESLAM recipe draws other random numbers, so only the backends are compared with torch-ref.
"""
from __future__ import annotations

import torch


from . import harness as H

OP = "raysample"
N_STRAT, N_SURF, BAND = 32, 8, 0.06


def sizes(s: H.Settings) -> list[tuple[str, int]]:
    if s.tiny:
        return [("tiny 32", 32)]
    return [("tracking 2000", 2000), ("mapping 4000", 4000), ("large 16384", 16384)]


def eslam_sample(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor,
                 n_stratified: int = N_STRAT, n_surface: int = N_SURF, band: float = BAND) -> torch.Tensor:
    """ESLAM-style sampling. depth, near, far (R,) -> (R, K_s + K_d) sorted depths; rays
    without depth (<= 0) get all K_s + K_d samples on [near, far]."""
    r, k = depth.shape[0], n_stratified + n_surface
    t_uni = torch.linspace(0.0, 1.0, n_stratified, device=depth.device, dtype=depth.dtype)
    t_surf = torch.linspace(-1.0, 1.0, n_surface, device=depth.device, dtype=depth.dtype)
    z = torch.empty(r, k, device=depth.device, dtype=depth.dtype)
    mask = depth > 0
    d, n, f = depth[mask][:, None], near[mask][:, None], far[mask][:, None]
    z_free = n + (f - n) * t_uni
    z_surf = torch.minimum(torch.maximum(d + band * t_surf, n), f)
    z[mask] = torch.sort(torch.cat([z_free, z_surf], -1), -1).values
    t_all = torch.linspace(0.0, 1.0, k, device=depth.device, dtype=depth.dtype)
    z[~mask] = near[~mask][:, None] + (far[~mask] - near[~mask])[:, None] * t_all
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    upper = torch.cat([mids, z[:, -1:]], -1)
    lower = torch.cat([z[:, :1], mids], -1)
    return lower + (upper - lower) * torch.rand(z.shape, device=z.device, dtype=z.dtype)


def build_inputs(n_rays: int, device, n_sets: int = 3, seed: int = 0) -> list[dict]:
    """Input sets: depth (R,) in [0.3, 5] m with 5 % missing, near = 0.1, far = 6 (R,)."""
    sets = []
    for i in range(n_sets):
        g = torch.Generator().manual_seed(seed * 1000 + 200 + i)
        depth = H.ray_depths(n_rays, g)
        sets.append({"depth": depth.to(device), "near": torch.full_like(depth, 0.1).to(device),
                     "far": torch.full_like(depth, 6.0).to(device), "seed": i})
    return sets


def min_bytes(r: int, k: int = N_STRAT + N_SURF, itemsize: int = 4) -> float:
    """depth, near, far read (3 R), the depths written (R K)."""
    return itemsize * (3 * r + r * k)


def impls(s: H.Settings) -> dict:
    def eslam_with(sample):
        def fn(x):
            with torch.no_grad():
                return (sample(x["depth"], x["near"], x["far"]),)
        return fn

    def via_ops(backend):
        sample = H.backend_op("sample_along_rays", backend, s)

        def fn(x):
            with torch.no_grad():
                return (sample(x["depth"], x["near"], x["far"], N_STRAT, N_SURF, BAND, x["seed"], True),)
        return fn

    return H.implementations("sample_along_rays", s, eslam_with(eslam_sample), via_ops("torch"), via_ops,
                             eslam_fn=(eslam_sample, eslam_with))


def run(s: H.Settings) -> list[dict]:
    rows = []
    k = N_STRAT + N_SURF
    for case, r in H.select(sizes(s), s):
        inputs = build_inputs(r, s.device, s.n_sets, s.seed)
        rows += H.run_case(OP, case, {"rays": r, "samples": k, "stratified": N_STRAT, "surface": N_SURF},
                           impls(s), inputs, s, min_bytes(r, k), None, compare=("warp", "taichi"))
    return rows
