"""Mapping: local bundle adjustment of the map and the poses of overlapping keyframes.

Each call optimises the field and, jointly, the poses of the selected keyframes and of the
current frame; the oldest keyframe of the window (and keyframe 0, the world anchor) stays fixed.
"""
from __future__ import annotations

import torch

from .config import LossConfig, MappingConfig, RenderConfig
from .geometry import apply_delta
from .keyframes import KeyframeDatabase, backproject
from .losses import rendering_loss, smoothness
from .render import pixel_dirs, render_rays, rays_world


def map_optimizer(field, cfg: MappingConfig) -> torch.optim.Optimizer:
    decoders = list(field.geo_decoder.parameters()) + list(field.color_decoder.parameters())
    return torch.optim.Adam([
        {"params": [field.features], "lr": cfg.lr_features},
        {"params": decoders, "lr": cfg.lr_decoders},
        {"params": [field.log_beta], "lr": cfg.lr_beta},
    ])


class Mapper:
    def __init__(self, cfg: MappingConfig, loss_cfg: LossConfig, render_cfg: RenderConfig,
                 truncation: float, keyframes: KeyframeDatabase, seed: int = 0):
        self.cfg, self.loss_cfg, self.render_cfg = cfg, loss_cfg, render_cfg
        self.truncation, self.kfs = truncation, keyframes
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.optimizer = None
        self._field_id = None
        self.step = 0

    def _optimizer_for(self, field):
        key = (id(field), id(field.features))
        if self.optimizer is None or self._field_id != key:   # new field or grown planes
            self.optimizer = map_optimizer(field, self.cfg)
            self._field_id = key
        return self.optimizer

    def select_window(self, depth: torch.Tensor, T_wc: torch.Tensor, candidates: list[int]) -> list[int]:
        """Keyframes that see the current frame's points: the most recent, then random ones
        among those with overlap > 0 (PLGSLAM local BA: only visually overlapping keyframes)."""
        if not candidates:
            return []
        pts = backproject(depth, self.kfs.K, T_wc, 256, self.gen)
        if pts.shape[0] == 0:
            return candidates[-1:]
        score = self.kfs.overlap(pts, candidates).cpu()
        seen = [c for c, s in zip(candidates, score.tolist()) if s > 0.0 and c != candidates[-1]]
        k = max(self.cfg.window - 2, 0)
        if len(seen) > k:
            perm = torch.randperm(len(seen), generator=self.gen)[:k].tolist()
            seen = [seen[i] for i in sorted(perm)]
        return sorted(set(seen + [candidates[-1]]))

    def run(self, field, rgb, depth, T_wc, iters: int, window: list[int], max_depth: float,
            optimize_poses: bool | None = None, extra_loss=None):
        """Optimise ``field`` (and poses) on the window keyframes plus the current frame.

        Returns the refined current pose (4, 4); refined keyframe poses are written back."""
        cfg = self.cfg
        optimize_poses = cfg.optimize_poses if optimize_poses is None else optimize_poses
        dev = depth.device
        opt = self._optimizer_for(field)
        n_w = len(window)
        fixed = torch.zeros(n_w + 1, dtype=torch.bool, device=dev)
        if n_w:
            fixed[0] = True                       # the oldest keyframe of the window
            fixed[:n_w] |= torch.tensor([i == 0 for i in window], device=dev)
        base = torch.cat([self.kfs.poses[window], T_wc.detach()[None]]) if n_w else T_wc.detach()[None]
        delta = torch.zeros(n_w + 1, 6, device=dev, requires_grad=optimize_poses)
        pose_opt = None
        if optimize_poses and not bool(fixed.all()):
            pose_opt = torch.optim.Adam([delta], lr=cfg.lr_pose)
        h, w = depth.shape
        n_cur = max(cfg.pixels // (n_w + 1), 1)
        for _ in range(iters):
            poses = apply_delta(base, torch.where(fixed[:, None], torch.zeros_like(delta), delta))
            uv_c = torch.stack([torch.randint(0, w, (n_cur,), generator=self.gen),
                                torch.randint(0, h, (n_cur,), generator=self.gen)], -1).to(dev)
            cols, deps = [rgb[uv_c[:, 1], uv_c[:, 0]]], [depth[uv_c[:, 1], uv_c[:, 0]]]
            which, uvs = [torch.full((n_cur,), n_w, dtype=torch.long, device=dev)], [uv_c.float()]
            if n_w:
                wh, uv, c, d = self.kfs.sample(window, cfg.pixels - n_cur, self.gen)
                which, uvs, cols, deps = [wh] + which, [uv] + uvs, [c] + cols, [d] + deps
            which, uv, col, dep = torch.cat(which), torch.cat(uvs), torch.cat(cols), torch.cat(deps)
            o, d = rays_world(poses[which], pixel_dirs(uv, self.kfs.K))
            r = render_rays(field, o, d, dep, self.render_cfg, seed=10_000_019 + self.step, max_depth=max_depth)
            self.step += 1
            mask = torch.ones_like(dep, dtype=torch.bool)
            loss, _ = rendering_loss(r, col, dep, mask, self.loss_cfg, self.truncation)
            if self.loss_cfg.smooth > 0:
                loss = loss + self.loss_cfg.smooth * smoothness(field, self.loss_cfg, self.gen)
            if extra_loss is not None:
                loss = loss + extra_loss(poses)
            opt.zero_grad(set_to_none=True)
            if pose_opt is not None:
                pose_opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if pose_opt is not None:
                pose_opt.step()
        with torch.no_grad():
            final = apply_delta(base, torch.where(fixed[:, None], torch.zeros_like(delta), delta))
            if n_w and optimize_poses:
                self.kfs.poses[window] = final[:n_w]
        return final[-1].detach()
