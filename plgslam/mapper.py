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
    """Local BA (window of overlapping keyframes + the current frame) and global BA (keyframes
    drawn from the whole database). Both minimise the rendering losses, the neural warping
    losses between frame pairs and the SIFT reprojection error, over map and poses jointly."""

    def __init__(self, cfg: MappingConfig, loss_cfg: LossConfig, render_cfg: RenderConfig,
                 truncation: float, keyframes: KeyframeDatabase, ba_cfg=None, seed: int = 0):
        from .config import GlobalBAConfig
        self.cfg, self.loss_cfg, self.render_cfg = cfg, loss_cfg, render_cfg
        self.ba = ba_cfg or GlobalBAConfig()
        self.truncation, self.kfs = truncation, keyframes
        self.gen = torch.Generator().manual_seed(seed + 1)
        self.optimizers: dict = {}
        self.step = 0

    def _optimizer_for(self, field, scale: float = 1.0):
        key = (id(field), id(field.features), scale)
        if key not in self.optimizers:          # new field, new scale or grown planes: fresh state
            self.optimizers = {k: v for k, v in self.optimizers.items()
                               if k[0] != id(field) or k[1] == id(field.features)}
            opt = map_optimizer(field, self.cfg)
            for g in opt.param_groups:
                g["lr"] *= scale
            self.optimizers[key] = opt
        return self.optimizers[key]

    def forget(self, field):
        """Drop the optimiser state of a field that is frozen."""
        self.optimizers = {k: v for k, v in self.optimizers.items() if k[0] != id(field)}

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

    def _ba_terms(self, r, o, d, which, poses, images, slot_of, matches):
        """Warping (each slot into the next, the last into the one before) + reprojection."""
        n = poses.shape[0]
        partner = torch.arange(1, n + 1, device=poses.device)
        partner[-1] = n - 2
        loss = r["depth"].sum() * 0
        if n < 2:
            return loss
        if self.ba.warp_color > 0 or self.ba.warp_depth > 0:
            lc, ld = warping_loss(r, o, d, which, partner, poses, images, self.kfs.K)
            loss = loss + self.ba.warp_color * lc + self.ba.warp_depth * ld
        if self.ba.reprojection > 0 and matches:
            loss = loss + self.ba.reprojection * reprojection_loss(matches, slot_of, poses, self.kfs.K)
        return loss

    def run(self, field, rgb, depth, T_wc, iters: int, window: list[int], max_depth: float,
            optimize_poses: bool | None = None, current_kf: int = -1, matches: dict | None = None):
        """Local BA: optimise ``field`` and the poses of the window keyframes and of the current
        frame (the oldest window keyframe and keyframe 0 fixed). Refined keyframe poses are
        written back; returns the refined current pose (4, 4)."""
        cfg = self.cfg
        optimize_poses = cfg.optimize_poses if optimize_poses is None else optimize_poses
        dev = depth.device
        opt = self._optimizer_for(field)
        n_w = len(window)
        fixed = torch.tensor([j == 0 or k == 0 for j, k in enumerate(window)] + [n_w == 0], device=dev)
        base = torch.cat([self.kfs.poses[window], T_wc.detach()[None]])
        delta = torch.zeros(n_w + 1, 6, device=dev, requires_grad=optimize_poses)
        pose_opt = torch.optim.Adam([delta], lr=cfg.lr_pose) if optimize_poses and not bool(fixed.all()) else None
        images = [self.kfs.image(k) for k in window] + [(rgb, depth)]
        slot_of = {k: j for j, k in enumerate(window)}
        if current_kf >= 0:
            slot_of[current_kf] = n_w
        h, w = depth.shape
        n_cur = max(cfg.pixels // (n_w + 1), 1)
        for _ in range(iters):
            poses = apply_delta(base, torch.where(fixed[:, None], torch.zeros_like(delta), delta))
            uv_c = torch.stack([torch.randint(0, w, (n_cur,), generator=self.gen),
                                torch.randint(0, h, (n_cur,), generator=self.gen)], -1).to(dev)
            which = [torch.full((n_cur,), n_w, dtype=torch.long, device=dev)]
            uvs, cols, deps = [uv_c.float()], [rgb[uv_c[:, 1], uv_c[:, 0]]], [depth[uv_c[:, 1], uv_c[:, 0]]]
            if n_w:
                wh, uv, c, dd = self.kfs.sample(window, cfg.pixels - n_cur, self.gen)
                which, uvs, cols, deps = [wh] + which, [uv] + uvs, [c] + cols, [dd] + deps
            which, uv, col, dep = torch.cat(which), torch.cat(uvs), torch.cat(cols), torch.cat(deps)
            o, d = rays_world(poses[which], pixel_dirs(uv, self.kfs.K))
            r = render_rays(field, o, d, dep, self.render_cfg, seed=10_000_019 + self.step, max_depth=max_depth)
            self.step += 1
            loss, _ = rendering_loss(r, col, dep, torch.ones_like(dep, dtype=torch.bool), self.loss_cfg,
                                     self.truncation)
            if self.loss_cfg.smooth > 0:
                loss = loss + self.loss_cfg.smooth * smoothness(field, self.loss_cfg, self.gen)
            if pose_opt is not None:
                loss = loss + self._ba_terms(r, o, d, which, poses, images, slot_of, matches)
            opt.zero_grad(set_to_none=True)
            if pose_opt is not None:
                pose_opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if pose_opt is not None:
                pose_opt.step()
        with torch.no_grad():
            final = apply_delta(base, torch.where(fixed[:, None], torch.zeros_like(delta), delta))
            if n_w and pose_opt is not None:
                self.kfs.poses[window] = final[:n_w]
        return final[-1].detach()

    def global_ba(self, fields: dict, max_depth: float, matches: dict | None = None) -> list[int]:
        """Global BA: keyframes drawn at random from the whole database; their poses and the
        submaps they were mapped into (``fields``: submap index -> field) optimised jointly;
        keyframe 0 fixed. Returns the keyframe ids it refined."""
        n = len(self.kfs)
        if n < 2:
            return []
        k = min(self.ba.keyframes, n)
        ids = sorted(torch.randperm(n, generator=self.gen)[:k].tolist())
        dev = self.kfs.poses.device
        subs = [self.kfs.frames[i].submap for i in ids]
        opts = [self._optimizer_for(fields[s], self.ba.lr_map_scale) for s in sorted(set(subs))]
        fixed = torch.tensor([i == 0 for i in ids], device=dev)
        base = self.kfs.poses[ids].clone()
        delta = torch.zeros(len(ids), 6, device=dev, requires_grad=True)
        pose_opt = torch.optim.Adam([delta], lr=self.ba.lr_pose)
        images = [self.kfs.image(i) for i in ids]
        slot_of = {i: j for j, i in enumerate(ids)}
        sub_of_slot = torch.tensor(subs, device=dev)
        for _ in range(self.ba.iters):
            poses = apply_delta(base, torch.where(fixed[:, None], torch.zeros_like(delta), delta))
            which, uv, col, dep = self.kfs.sample(ids, self.ba.pixels, self.gen)
            o, d = rays_world(poses[which], pixel_dirs(uv, self.kfs.K))
            parts = {}
            loss = 0
            for s in sorted(set(subs)):
                m = sub_of_slot[which] == s
                r = render_rays(fields[s], o[m], d[m], dep[m], self.render_cfg, seed=20_000_033 + self.step,
                                max_depth=max_depth)
                l, _ = rendering_loss(r, col[m], dep[m], torch.ones_like(dep[m], dtype=torch.bool),
                                      self.loss_cfg, self.truncation)
                loss = loss + l * m.float().mean()
                parts[s] = (m, r)
            self.step += 1
            r_all = {key: torch.zeros(len(dep), *parts[subs[0]][1][key].shape[1:], device=dev)
                     for key in ("depth", "color")}
            for m, r in parts.values():
                for key in r_all:
                    r_all[key] = r_all[key].index_put((m.nonzero()[:, 0],), r[key])
            loss = loss + self._ba_terms(r_all, o, d, which, poses, images, slot_of, matches)
            for opt in opts:
                opt.zero_grad(set_to_none=True)
            pose_opt.zero_grad(set_to_none=True)
            loss.backward()
            for opt in opts:
                opt.step()
            pose_opt.step()
        with torch.no_grad():
            self.kfs.poses[ids] = apply_delta(base, torch.where(fixed[:, None], torch.zeros_like(delta), delta))
        return ids


# ---- terms of the bundle adjustment between keyframe pairs -------------------------------------

def _bilinear(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Sample (H, W, C) ``img`` at (M, 2) pixel coordinates -> (M, C)."""
    h, w = img.shape[:2]
    g = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1).view(1, 1, -1, 2)
    out = torch.nn.functional.grid_sample(img.permute(2, 0, 1)[None], g, align_corners=True)
    return out[0, :, 0].t()


def project(K: torch.Tensor, T_wc: torch.Tensor, x_w: torch.Tensor):
    """World points (M, 3) into cameras T_wc (M, 4, 4) or (4, 4): (uv (M, 2), z (M,))."""
    R, t = T_wc[..., :3, :3], T_wc[..., :3, 3]
    pc = (R.transpose(-1, -2) @ (x_w - t)[..., None])[..., 0]
    z = pc[:, 2]
    uv = torch.stack([K[0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K[0, 2],
                      K[1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K[1, 2]], -1)
    return uv, z


def warping_loss(r, o, d, which, partner, poses, images, K):
    """Neural warping losses (PLGSLAM eq. 6): the surface point rendered along a ray of
    frame ``which`` is moved by the relative pose into frame ``partner[which]``, where its
    rendered colour and its depth must match that frame's observation.

    Args: r: render dict; o, d: (R, 3) rays; which: (R,) frame slot of each ray;
        partner: (S,) long, the slot each slot warps into (-1: none); poses: (S, 4, 4);
        images: list of S (rgb (H, W, 3), depth (H, W)).
    Returns: (colour loss, depth loss) scalars."""
    tgt = partner[which]
    ok = tgt >= 0
    if not bool(ok.any()):
        z = r["depth"].sum() * 0
        return z, z
    x = o[ok] + r["depth"][ok, None] * d[ok]
    uv, z = project(K, poses[tgt[ok]], x)
    h, w = images[0][1].shape
    inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    c_err, d_err = [], []
    for s in torch.unique(tgt[ok]).tolist():
        m = inside & (tgt[ok] == s)
        if not bool(m.any()):
            continue
        rgb_t, dep_t = images[s]
        col = _bilinear(rgb_t, uv[m])
        dep = _bilinear(dep_t[..., None], uv[m])[:, 0]
        valid = dep > 0
        c_err.append((r["color"][ok][m] - col).abs().sum(-1))
        d_err.append(torch.where(valid & ((dep - z[m]).abs() < 0.2), (dep - z[m]).abs(), torch.zeros_like(dep)))
    if not c_err:
        zero = r["depth"].sum() * 0
        return zero, zero
    return torch.cat(c_err).mean(), torch.cat(d_err).mean()


def reprojection_loss(matches: dict, slot_of: dict, poses: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """SIFT reprojection error (PLGSLAM eq. 7), Huber(3 px), mean over the matches of every
    keyframe pair (a, b) with both a and b in ``slot_of`` (keyframe id -> pose slot)."""
    terms = []
    for (a, b), m in matches.items():
        if m is None or a not in slot_of or b not in slot_of:
            continue
        P_a, uv_b = m[0].to(poses.device), m[1].to(poses.device)
        Ta, Tb = poses[slot_of[a]], poses[slot_of[b]]
        x_w = (Ta[:3, :3] @ P_a.t()).t() + Ta[:3, 3]
        uv, _ = project(K, Tb, x_w)
        terms.append(torch.nn.functional.huber_loss(uv, uv_b, delta=3.0, reduction="none").sum(-1))
    if not terms:
        return poses.sum() * 0
    return torch.cat(terms).mean()
