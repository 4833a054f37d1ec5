"""Rays from pixels, sampling, field queries and compositing (PLGSLAM Sec. 3.3)."""
from __future__ import annotations

import torch

from . import ops
from .config import RenderConfig
from .field import Field


def pixel_dirs(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(R, 2) pixel coordinates (x, y) -> (R, 3) camera-frame directions with z = 1."""
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], -1)


def rays_world(T_wc: torch.Tensor, dirs_cam: torch.Tensor):
    """Poses (4, 4) or (R, 4, 4) and (R, 3) camera directions -> world origins, directions.
    A point at depth z along a ray is ``o + z * d`` (z is the camera-frame depth)."""
    R = T_wc[..., :3, :3]
    d = (R @ dirs_cam[..., None])[..., 0]
    o = T_wc[..., :3, 3].expand_as(d)
    return o, d


def sample_depths(depth, cfg: RenderConfig, seed: int = 0, jitter: bool = True, max_depth: float = 10.0,
                  backend: str = "auto") -> torch.Tensor:
    """(R,) observed depths (0 = missing) -> (R, K) sorted sample depths: stratified up to
    ``far_factor`` x depth (``max_depth`` where missing) plus ``n_surface`` around the depth."""
    far = torch.where(depth > 0, depth * cfg.far_factor, torch.full_like(depth, max_depth))
    far = torch.maximum(far, torch.full_like(far, cfg.near + 1e-3))
    return ops.sample_along_rays(depth, cfg.near, far, cfg.n_stratified, cfg.n_surface,
                                 band=cfg.surface_band, seed=seed, jitter=jitter, backend=backend)


def query_samples(field: Field, origins, dirs, z):
    """SDF (R, K) and colour (R, K, 3) of ``field`` at depths ``z`` (R, K) along rays (R, 3)."""
    pts = origins[:, None, :] + z[..., None] * dirs[:, None, :]
    sdf, rgb = field(pts.reshape(-1, 3))
    r, k = z.shape
    return sdf.view(r, k), rgb.view(r, k, 3)


def render_samples(field: Field, origins, dirs, z):
    """Render rays (R, 3) of ``field`` at sample depths ``z`` (R, K).

    Returns:
        dict with depth (R,), color (R, 3), sdf (R, K), z (R, K).
    """
    sdf, rgb = query_samples(field, origins, dirs, z)
    d, c = ops.composite(sdf, rgb, z, field.beta, backend=field.backend)
    return {"depth": d, "color": c, "sdf": sdf, "z": z}


def render_rays(field: Field, origins, dirs, depth, cfg: RenderConfig, seed: int = 0, jitter: bool = True,
                max_depth: float = 10.0):
    """Render R rays of ``field``: :func:`sample_depths` then :func:`render_samples`.

    Args:
        origins, dirs: (R, 3) world rays; depth: (R,) observed depth (0 = missing).
    Returns:
        dict with depth (R,), color (R, 3), sdf (R, K), z (R, K).
    """
    z = sample_depths(depth, cfg, seed, jitter, max_depth, field.backend)
    return render_samples(field, origins, dirs, z)


@torch.no_grad()
def render_image(field: Field, T_wc: torch.Tensor, K: torch.Tensor, height: int, width: int, cfg: RenderConfig,
                 depth: torch.Tensor | None = None, chunk: int = 8192, max_depth: float = 10.0):
    """Dense rendering of a whole image (for evaluation and viewing).

    With an observed ``depth`` (H, W) rays sample around it; without, samples are stratified
    (midpoints) up to ``max_depth``. Returns depth (H, W) and colour (H, W, 3).
    """
    dev = field.features.device
    ys, xs = torch.meshgrid(torch.arange(height, device=dev), torch.arange(width, device=dev), indexing="ij")
    uv = torch.stack([xs, ys], -1).reshape(-1, 2).float()
    obs = torch.zeros(height * width, device=dev) if depth is None else depth.reshape(-1).to(dev)
    out_d, out_c = [], []
    for i in range(0, uv.shape[0], chunk):
        o, d = rays_world(T_wc.to(dev), pixel_dirs(uv[i:i + chunk], K.to(dev)))
        r = render_rays(field, o, d, obs[i:i + chunk], cfg, jitter=False, max_depth=max_depth)
        out_d.append(r["depth"])
        out_c.append(r["color"])
    return torch.cat(out_d).view(height, width), torch.cat(out_c).view(height, width, 3)
