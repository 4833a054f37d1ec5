"""Mapping: local bundle adjustment of the map and the poses of overlapping keyframes.

Each call optimises the field and, jointly, the poses of the selected keyframes and of the
current frame; the oldest keyframe of the window (and keyframe 0, the world anchor) stays fixed.
"""
from __future__ import annotations

import contextlib

import torch

from . import ops
from .config import LossConfig, MappingConfig, RenderConfig
from .geometry import apply_delta
from .keyframes import KeyframeDatabase, backproject
from .losses import pack_matches, packed_reprojection_loss, rendering_loss, smoothness, warping_loss
from .render import pixel_dirs, query_samples, rays_world, sample_depths


#: torch fuses Adam on the CPU from 2.4: one pass over each tensor, on the 19 MB of features
#: 2.8 against 8.8 ms a step on 2 cores
CPU_FUSED_ADAM = tuple(int(v) for v in torch.__version__.split(".")[:2]) >= (2, 4)


def map_optimizer(field, cfg: MappingConfig) -> torch.optim.Optimizer:
    decoders = list(field.geo_decoder.parameters()) + list(field.color_decoder.parameters())
    return torch.optim.Adam([
        {"params": [field.features], "lr": cfg.lr_features},
        {"params": decoders, "lr": cfg.lr_decoders},
        {"params": [field.log_beta], "lr": cfg.lr_beta},
    ], fused=field.features.is_cuda or CPU_FUSED_ADAM)      # one kernel per step on a GPU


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
        self.dgen = torch.Generator(device=keyframes.device).manual_seed(seed + 2)   # ray sampling
        self.optimizers: dict = {}
        self.step = 0
        self.recoveries = 0                  #: optimisation calls undone for a non-finite loss

    def state_dict(self, field) -> dict:
        """The generators, the step counter and the optimiser state of the active ``field``
        (only those of its current planes): ``{"gen", "rays", "step", "optim": [(scale, state)]}``."""
        optim = [(k[2], opt.state_dict()) for k, (opt, _) in self.optimizers.items()
                 if k[:2] == (id(field), id(field.features))]
        return {"gen": self.gen.get_state(), "rays": self.dgen.get_state(), "step": self.step, "optim": optim}

    def load_state_dict(self, st: dict, field) -> None:
        """Restore :meth:`state_dict`, its optimisers over ``field`` (the restored active one).
        A ray generator state of another device kind (a CUDA run on the CPU) seeds this one."""
        self.gen.set_state(st["gen"])
        rays = st["rays"]
        if rays.numel() == self.dgen.get_state().numel():
            self.dgen.set_state(rays)
        else:
            self.dgen.manual_seed(int.from_bytes(bytes(rays[:8].tolist()), "little") & (2**63 - 1))
        self.step = st["step"]
        for scale, sd in st["optim"]:
            self.optimizer_for(field, scale).load_state_dict(sd)

    def optimizer_for(self, field, scale: float = 1.0):
        """The Adam of ``field`` at learning-rate ``scale``; after the field grew, its state
        carries over (the features' moments regridded, zero on new texels)."""
        key = (id(field), id(field.features), scale)
        if key not in self.optimizers:          # new field, new scale or grown planes
            grown = [k for k in self.optimizers if k[0] == id(field) and k[2] == scale]
            opt = map_optimizer(field, self.cfg)
            for g in opt.param_groups:
                g["lr"] *= scale
            for k in grown:
                _carry_state(self.optimizers[k][0], self.optimizers[k][1], opt, field)
            self.optimizers = {k: v for k, v in self.optimizers.items()
                               if k[0] != id(field) or k[1] == id(field.features)}
            self.optimizers[key] = (opt, field.cells)
        return self.optimizers[key][0]

    def carry_over(self, field) -> None:
        """After ``field`` grew: its optimisers rebuilt over the new planes, their state carried."""
        for scale in {k[2] for k in self.optimizers if k[0] == id(field) and k[1] != id(field.features)}:
            self.optimizer_for(field, scale)

    def forget(self, field):
        """Drop the optimiser state of a field that is frozen."""
        self.optimizers = {k: v for k, v in self.optimizers.items() if k[0] != id(field)}

    def select_window(self, depth: torch.Tensor, T_wc: torch.Tensor, candidates: list[int]) -> list[int]:
        """Keyframes that see the current frame's points: the most recent, then random ones
        among those with overlap > 0 (PLGSLAM local BA: only visually overlapping keyframes)."""
        if not candidates:
            return []
        score = self._overlap(depth, T_wc, candidates)
        if score is None:
            return candidates[-1:]
        seen = [c for c, s in zip(candidates, score) if s > 0.0 and c != candidates[-1]]
        k = max(self.cfg.window - 2, 0)
        if len(seen) > k:
            perm = torch.randperm(len(seen), generator=self.gen)[:k].tolist()
            seen = [seen[i] for i in sorted(perm)]
        return sorted(set(seen + [candidates[-1]]))

    def _overlap(self, depth: torch.Tensor, T_wc: torch.Tensor, candidates: list[int]) -> list[float] | None:
        """Fraction of 256 random surface points of a (H, W) depth image at pose ``T_wc`` that
        each keyframe of ``candidates`` sees; None without valid depth."""
        pts = backproject(depth, self.kfs.K, T_wc, 256, self.gen)
        return None if pts.shape[0] == 0 else self.kfs.overlap(pts, candidates).cpu().tolist()

    def _ba_terms(self, r, o, d, which, poses, batch, packed):
        """Warping (each slot into the next, see :func:`_partners`) + reprojection."""
        n = poses.shape[0]
        loss = r["depth"].sum() * 0
        if n < 2:
            return loss
        if self.ba.warp_color > 0 or self.ba.warp_depth > 0:
            partner = _partners(n, poses.device)
            lc, ld = warping_loss(r, o, d, which, partner, poses, (batch.rgb, batch.depth), self.kfs.K)
            loss = loss + self.ba.warp_color * lc + self.ba.warp_depth * ld
        if self.ba.reprojection > 0 and packed is not None:
            loss = loss + self.ba.reprojection * packed_reprojection_loss(packed, poses, self.kfs.K)
        return loss

    def _rendering_loss(self, field, o, d, col, dep, seed: int, max_depth: float):
        """(loss, render dict) of rays o, d (R, 3) with observed colour (R, 3) and depth (R,)
        rendered from ``field`` at the ray samples of ``seed``; only rays ending inside it count."""
        z = sample_depths(dep, self.render_cfg, seed=seed, max_depth=max_depth, backend=field.backend)
        sdf, rgb = query_samples(field, o, d, z)
        return rendering_loss(sdf, rgb, z, field.beta, col, dep, _ends_inside(field, o, d, dep), self.loss_cfg,
                              self.truncation, backend=field.backend)

    def run(self, field, rgb, depth, T_wc, iters: int, window: list[int], max_depth: float,
            optimize_poses: bool | None = None, current_kf: int = -1, matches: dict | None = None,
            fixed_kfs=()):
        """Local BA: optimise ``field`` and the poses of the window keyframes and of the current
        frame (the oldest window keyframe, keyframe 0 and ``fixed_kfs`` fixed). Refined keyframe
        poses are written back; returns the refined current pose (4, 4). A non-finite loss restores the map and
        poses from before the call (counted in ``self.recoveries``)."""
        cfg = self.cfg
        optimize_poses = cfg.optimize_poses if optimize_poses is None else optimize_poses
        dev = depth.device
        opt = self.optimizer_for(field)
        n_w = len(window)
        fixed = [j == 0 or k == 0 or k in fixed_kfs for j, k in enumerate(window)] + [n_w == 0]
        free = ops.upload([[0.0 if f else 1.0] for f in fixed], torch.float32, dev)
        base = torch.cat([self.kfs.poses[window], T_wc.detach()[None]])
        optimize_poses = optimize_poses and not all(fixed)
        delta = torch.zeros(n_w + 1, 6, device=dev, requires_grad=optimize_poses)
        pose_opt = torch.optim.Adam([delta], lr=cfg.lr_pose, fused=delta.is_cuda) if optimize_poses else None
        batch = self.kfs.batch(window, extra=[(rgb, depth)])
        slot_of = {k: j for j, k in enumerate(window)}
        if current_kf >= 0:
            slot_of[current_kf] = n_w
        packed = pack_matches(matches, slot_of, dev) if optimize_poses and self.ba.reprojection > 0 else None
        steps = [opt] + ([pose_opt] if pose_opt is not None else [])
        with _guarded(self, field, steps) as finite:
            for _ in range(iters):
                poses = apply_delta(base, delta * free)
                which, uv, col, dep = batch.sample(cfg.pixels, self.dgen)
                o, d = rays_world(poses[which], pixel_dirs(uv, self.kfs.K))
                loss, r = self._rendering_loss(field, o, d, col, dep, 10_000_019 + self.step, max_depth)
                self.step += 1
                if self.loss_cfg.smooth > 0:
                    loss = loss + self.loss_cfg.smooth * smoothness(field, self.loss_cfg, self.gen)
                if pose_opt is not None:
                    loss = loss + self._ba_terms(r, o, d, which, poses, batch, packed)
                finite.step(loss)
        with torch.no_grad():
            final = apply_delta(base, delta * free) if finite.ok else base
            if n_w and pose_opt is not None:
                self.kfs.poses[window] = final[:n_w]
        return final[-1].detach()

    def global_keyframes(self, max_submaps: int | None = None) -> list[int]:
        """``ba.keyframes`` keyframes drawn at random from the whole database, from at most
        ``max_submaps`` submaps (those of the first keyframes taken)."""
        n = len(self.kfs)
        ids, subs = [], set()
        for i in torch.randperm(n, generator=self.gen).tolist():
            if len(ids) >= min(self.ba.keyframes, n):
                break
            s = self.kfs.frames[i].submap
            if i in ids or (s not in subs and max_submaps is not None and len(subs) >= max_submaps):
                continue
            subs.add(s)
            ids.append(i)
        return ids

    def global_ba(self, fields: dict, max_depth: float, matches: dict | None = None,
                  ids: list[int] | None = None) -> list[int]:
        """Global BA: keyframes ``ids`` (default :meth:`global_keyframes`); their poses and the
        submaps they were mapped into (``fields``: submap index -> field) optimised jointly (the
        submaps alone without ``optimize_poses``); keyframe 0 fixed. Each keyframe's rays render
        in its own submap; each keyframe warps into the next. Returns the refined keyframe ids."""
        if len(self.kfs) < 2:
            return []
        ids = self.global_keyframes() if ids is None else ids
        ids = sorted(ids, key=lambda i: (self.kfs.frames[i].submap, i))   # rays of a submap contiguous
        dev = self.kfs.poses.device
        subs = [self.kfs.frames[i].submap for i in ids]
        free = ops.upload([[0.0 if i == 0 else 1.0] for i in ids], torch.float32, dev)
        base = self.kfs.poses[ids].clone()
        delta = torch.zeros(len(ids), 6, device=dev, requires_grad=self.ba.optimize_poses)
        pose_opt = torch.optim.Adam([delta], lr=self.ba.lr_pose, fused=delta.is_cuda) if delta.requires_grad else None
        batch = self.kfs.batch(ids)
        starts = batch.slot_starts(self.ba.pixels)
        spans = {s: (starts[subs.index(s)], starts[len(subs) - subs[::-1].index(s)]) for s in dict.fromkeys(subs)}
        slot_of = {i: j for j, i in enumerate(ids)}
        packed = pack_matches(matches, slot_of, dev) if pose_opt is not None and self.ba.reprojection > 0 else None
        trained = list(spans)                                             # the maps the rays see
        opts = [self.optimizer_for(fields[s], self.ba.lr_map_scale) for s in trained]
        with _guarded(self, [fields[s] for s in trained], opts + ([pose_opt] if pose_opt else [])) as finite:
            for _ in range(self.ba.iters):
                poses = apply_delta(base, delta * free)
                which, uv, col, dep = batch.sample(self.ba.pixels, self.dgen)
                o, d = rays_world(poses[which], pixel_dirs(uv, self.kfs.K))
                loss, renders = 0, []
                for f, a, b in [(fields[s], a, b) for s, (a, b) in spans.items()]:     # (field, ray slice)
                    if b == a:
                        continue
                    l, r = self._rendering_loss(f, o[a:b], d[a:b], col[a:b], dep[a:b], 20_000_033 + self.step,
                                                max_depth)
                    loss = loss + l * ((b - a) / len(dep))
                    renders.append(r)
                self.step += 1
                if pose_opt is not None:
                    r_all = {key: torch.cat([r[key] for r in renders]) for key in ("depth", "color")}
                    loss = loss + self._ba_terms(r_all, o, d, which, poses, batch, packed)
                finite.step(loss)
        if finite.ok and pose_opt is not None:
            with torch.no_grad():
                self.kfs.poses[ids] = apply_delta(base, delta * free)
        return ids


def _partners(n: int, device) -> torch.Tensor:
    """(n,) long: the slot each of ``n`` slots warps into: the next one (the last into the one before)."""
    partner = torch.arange(1, n + 1, device=device)
    partner[-1] = n - 2
    return partner


@torch.no_grad()
def _carry_state(old: torch.optim.Optimizer, old_cells, new: torch.optim.Optimizer, field) -> None:
    """Adam state of ``old`` (the field's box was ``old_cells``) into ``new`` over the grown
    ``field``: the same parameters keep theirs, the replaced features get it regridded."""
    for g_old, g_new in zip(old.param_groups, new.param_groups):
        for p_old, p_new in zip(g_old["params"], g_new["params"]):
            st = old.state.get(p_old)
            if not st:
                continue
            if p_old is p_new:
                new.state[p_new] = st
            elif p_new is field.features:
                new.state[p_new] = {k: field.regrid(v, old_cells) if k.startswith("exp_avg") else v
                                    for k, v in st.items()}


def _ends_inside(field, o, d, depth) -> torch.Tensor:
    """(R,) bool: rays whose observed surface point lies inside ``field``'s box. The others
    would render the box's edge as their surface and teach the map a false wall there."""
    return field.contains(o + depth[:, None] * d)


class _Finite:
    """Steps optimisers on a loss and remembers, on the device, whether every loss was finite."""

    def __init__(self, optimizers, device):
        self.optimizers, self.bad, self.ok = optimizers, torch.zeros((), dtype=torch.bool, device=device), True

    def step(self, loss: torch.Tensor) -> None:
        self.bad |= ~torch.isfinite(loss.detach())
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        for opt in self.optimizers:
            opt.step()


@contextlib.contextmanager
def _guarded(mapper: Mapper, fields, optimizers):
    """Run an optimisation loop with the ops' value checks off (no host-device syncs); one check
    at the end: a non-finite loss restores the fields' parameters and drops their optimiser state."""
    fields = fields if isinstance(fields, list) else [fields]
    saved = [[p.detach().clone() for p in f.parameters()] for f in fields]
    finite = _Finite(optimizers, saved[0][0].device)
    with ops.trusted_inputs():
        yield finite
    if bool(finite.bad):
        finite.ok = False
        mapper.recoveries += 1
        with torch.no_grad():
            for f, ps in zip(fields, saved):
                for p, v in zip(f.parameters(), ps):
                    p.copy_(v)
                mapper.forget(f)
