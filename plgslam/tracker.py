"""Per-frame camera tracking: the pose is optimised through the rendering losses of a frozen map.

The pose is the constant-velocity prediction updated by a minimal 6-vector (rotation about
the camera centre, translation); outlier pixels (depth error > k x median) are masked out.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import ops
from .config import LossConfig, RenderConfig, TrackingConfig
from .geometry import apply_delta, invert, orthonormalize
from .losses import rendering_loss
from .render import pixel_dirs, render_rays, rays_world


@dataclass
class TrackResult:
    pose: torch.Tensor         #: (4, 4) T_wc
    loss: float                #: final loss of the kept pose
    failed: bool = False       #: True: too few valid pixels or a loss jump; pose = prediction
    reason: str = ""


def predict_pose(poses: list[torch.Tensor], const_velocity: bool = True) -> torch.Tensor:
    """Constant-velocity prediction from the last two poses (or the last one)."""
    if len(poses) < 2 or not const_velocity:
        return poses[-1].clone()
    a, b = poses[-2].double(), poses[-1].double()
    return orthonormalize(b @ (invert(a) @ b)).to(poses[-1].dtype)


def sample_pixels(depth: torch.Tensor, n: int, border: int, generator: torch.Generator):
    """(n, 2) uv of random pixels with valid depth away from the border (fewer if scarce)."""
    h, w = depth.shape
    valid = torch.zeros_like(depth, dtype=torch.bool)
    valid[border:h - border, border:w - border] = depth[border:h - border, border:w - border] > 0
    ys, xs = torch.nonzero(valid, as_tuple=True)
    if ys.numel() == 0:
        return depth.new_zeros(0, 2)
    pick = torch.randint(0, ys.numel(), (n,), generator=generator).to(ys.device)
    return torch.stack([xs[pick], ys[pick]], -1).float()


class Tracker:
    def __init__(self, cfg: TrackingConfig, loss_cfg: LossConfig, render_cfg: RenderConfig,
                 truncation: float, K: torch.Tensor, seed: int = 0):
        self.cfg, self.loss_cfg, self.render_cfg = cfg, loss_cfg, render_cfg
        self.truncation, self.K = truncation, K
        self.gen = torch.Generator().manual_seed(seed)
        self.step = 0

    def track(self, field, rgb: torch.Tensor, depth: torch.Tensor, T_init: torch.Tensor,
              max_depth: float) -> TrackResult:
        """Optimise the pose of one frame (rgb (H, W, 3) in [0, 1], depth (H, W) metres)."""
        cfg = self.cfg
        h, w = depth.shape
        inner = depth[cfg.border:h - cfg.border, cfg.border:w - cfg.border]
        frac = float((inner > 0).float().mean()) if inner.numel() else 0.0
        if frac < cfg.min_valid_fraction:
            return TrackResult(T_init, float("nan"), True, f"only {frac:.1%} valid depth pixels")
        uv = sample_pixels(depth, 4 * cfg.pixels, cfg.border, self.gen)
        ys, xs = uv[:, 1].long(), uv[:, 0].long()
        dirs = pixel_dirs(uv, self.K)
        o0, d0 = rays_world(T_init, dirs)
        known = field.is_seen(o0 + depth[ys, xs][:, None] * d0)   # rays that end in mapped space
        if float(known.float().mean()) < cfg.min_known_fraction:
            return TrackResult(T_init, float("nan"), True, f"only {float(known.float().mean()):.1%} of the view is mapped")
        keep = torch.nonzero(known)[:, 0][:cfg.pixels]
        uv, ys, xs, dirs = uv[keep], ys[keep], xs[keep], dirs[keep]
        obs_c, obs_d = rgb[ys, xs], depth[ys, xs]
        field.requires_grad_(False)
        try:
            with ops.trusted_inputs():           # no host-device syncs in the loop; the loss is checked after
                best_loss, best_delta = self._optimise(field, T_init, dirs, obs_c, obs_d, max_depth)
        finally:
            field.requires_grad_(True)
        loss_val = float(best_loss)
        if not torch.isfinite(best_loss):
            return TrackResult(T_init, loss_val, True, "non-finite tracking loss")
        step_t = float(best_delta[3:].norm())
        step_r = float(best_delta[:3].norm())
        if step_t > cfg.max_step_trans or step_r > cfg.max_step_rot:
            return TrackResult(T_init, loss_val, True,
                               f"pose jumped {step_t:.2f} m / {step_r:.2f} rad from the prediction")
        return TrackResult(apply_delta(T_init, best_delta), loss_val)

    def _optimise(self, field, T_init, dirs, obs_c, obs_d, max_depth):
        """Adam on the 6-vector update of ``T_init``; returns (lowest loss, its update), both on
        the device (the lowest loss is kept, not the last: a late step may overshoot)."""
        cfg, dev = self.cfg, obs_d.device
        rot = torch.zeros(3, device=dev, requires_grad=True)
        trans = torch.zeros(3, device=dev, requires_grad=True)
        opt = torch.optim.Adam([{"params": [rot], "lr": cfg.lr_rot}, {"params": [trans], "lr": cfg.lr_trans}],
                               fused=dev.type == "cuda")
        best_loss = torch.tensor(float("inf"), device=dev)
        best_delta = torch.zeros(6, device=dev)
        for _ in range(cfg.iters):
            delta = torch.cat([rot, trans])
            o, d = rays_world(apply_delta(T_init, delta), dirs)
            r = render_rays(field, o, d, obs_d, self.render_cfg, seed=self.step, max_depth=max_depth)
            self.step += 1
            err = (r["depth"] - obs_d).abs().detach()
            mask = err < cfg.robust_k * err.median().clamp_min(1e-3)
            loss, _ = rendering_loss(r, obs_c, obs_d, mask, self.loss_cfg, self.truncation, cfg.use_sdf_losses)
            better = loss.detach() < best_loss      # NaN is never better
            best_delta = torch.where(better, delta.detach(), best_delta)
            best_loss = torch.where(better, loss.detach(), best_loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return best_loss, best_delta
