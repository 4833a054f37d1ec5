"""Mapping: local bundle adjustment of the map and the poses of overlapping keyframes.

Each call optimises the field and, jointly, the poses of the selected keyframes and of the
current frame; the oldest keyframe of the window (and keyframe 0, the world anchor) stays fixed.
"""
from __future__ import annotations

import contextlib
import functools
import itertools
import logging

import torch

from . import ops
from .ba_step import BAInputs, BAStep, draw_rays
from .config import LossConfig, MappingConfig, RenderConfig
from .geometry import apply_delta
from .keyframes import KeyframeDatabase, backproject
from .losses import pack_matches, packed_reprojection_loss, rendering_loss, smoothness, warping_loss
from .render import pixel_dirs, query_samples, rays_world, sample_depths

log = logging.getLogger(__name__)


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
        self.ba_steps: dict[str, BAStep] = {}   #: "local" / "global" -> its captured step (CUDA graphs)
        self.captures = 0                    #: BA steps captured as CUDA graphs so far
        self.graph_error: str | None = None  #: why BA graphs were turned off (None: not tried or working)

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
        """Drop the optimiser state and the captured BA steps of a field that is frozen."""
        self.optimizers = {k: v for k, v in self.optimizers.items() if k[0] != id(field)}
        self.ba_steps = {k: v for k, v in self.ba_steps.items() if all(f is not field for f in v.fields)}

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

    def _ba_terms(self, r, o, d, which, poses, inp: BAInputs):
        """Warping (each slot into the next, see :func:`_partners`) + reprojection."""
        n = poses.shape[0]
        loss = r["depth"].sum() * 0
        if n < 2:
            return loss
        if self.ba.warp_color > 0 or self.ba.warp_depth > 0:
            partner = _partners(n, poses.device)
            lc, ld = warping_loss(r, o, d, which, partner, poses, (inp.rgb, inp.depth), self.kfs.K)
            loss = loss + self.ba.warp_color * lc + self.ba.warp_depth * ld
        if self.ba.reprojection > 0 and inp.matches is not None:
            loss = loss + self.ba.reprojection * packed_reprojection_loss(inp.matches, poses, self.kfs.K, inp.weight)
        return loss

    def _ba_loss(self, spans, inp: BAInputs) -> torch.Tensor:
        """() the loss of one BA iteration: the rendering loss of the rays ``a:b`` in the field of
        each (field, a, b) of ``spans``, weighted by their share, plus the BA terms when poses move."""
        poses = apply_delta(inp.base, inp.delta * inp.free)
        r = inp.rays
        o, d = rays_world(poses[r.which], pixel_dirs(r.uv, self.kfs.K))
        n, loss, renders = r.dep.shape[0], 0, []
        for f, a, b in spans:
            part, out = rendering_loss(*query_samples(f, o[a:b], d[a:b], r.z[a:b]), r.z[a:b], f.beta, r.col[a:b],
                                       r.dep[a:b], _ends_inside(f, o[a:b], d[a:b], r.dep[a:b]), self.loss_cfg,
                                       self.truncation, backend=f.backend)
            loss = loss + (part if b - a == n else part * ((b - a) / n))
            renders.append(out)
        if inp.delta.requires_grad:
            r_all = renders[0] if len(renders) == 1 else {k: torch.cat([x[k] for x in renders]) for k in ("depth", "color")}
            loss = loss + self._ba_terms(r_all, o, d, r.which, poses, inp)
        return loss

    def _rays(self, batch, n: int, iters: int, seed: int, max_depth: float, backend: str):
        """The rays of ``iters`` iterations (:func:`plgslam.ba_step.draw_rays`), seeds from ``seed + self.step``."""
        depths = lambda dep, s: sample_depths(dep, self.render_cfg, seed=s, max_depth=max_depth, backend=backend)  # noqa: E731
        rays = draw_rays(batch, n, iters, self.dgen, depths, seed + self.step)
        self.step += iters
        return rays

    def _graphs_on(self, device) -> bool:
        """Whether BA steps on ``device`` run as captured CUDA graphs."""
        return self.cfg.cuda_graph and torch.device(device).type == "cuda" and self.graph_error is None

    @staticmethod
    def _pose_optimizer(delta: torch.Tensor, lr: float) -> torch.optim.Optimizer:
        return torch.optim.Adam([delta], lr=lr, fused=delta.is_cuda)

    def _ba_step(self, kind: str, spans, inputs: BAInputs) -> BAStep:
        """The BA step of ``spans`` over ``inputs``: on CUDA (``mapping.cuda_graph``) the captured
        graph kept for ``kind`` if it fits, else one captured now; eager otherwise, or after a
        failed capture (graphs then stay off, with a warning)."""
        loss_fn = functools.partial(self._ba_loss, spans)
        if self._graphs_on(inputs.base.device):
            try:
                step = self.ba_steps.get(kind)
                if step is None or not step.fits(spans, inputs):
                    self.ba_steps.pop(kind, None)                # its memory goes before the next is captured
                    step = self.ba_steps[kind] = BAStep(loss_fn, inputs, spans, True)
                    self.captures += 1
                step.inputs.load(inputs)
                return step
            except Exception as e:                                # noqa: BLE001 - any failure: run eagerly
                self.graph_error = f"{type(e).__name__}: {e}"
                self.ba_steps.clear()
                log.warning("bundle adjustment runs without CUDA graphs: %s", self.graph_error)
        return BAStep(loss_fn, inputs, spans, False)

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
        batch = self.kfs.batch(window, extra=[(rgb, depth)])
        slot_of = {k: j for j, k in enumerate(window)}
        if current_kf >= 0:
            slot_of[current_kf] = n_w
        packed = pack_matches(matches, slot_of, dev) if optimize_poses and self.ba.reprojection > 0 else None
        rays = self._rays(batch, cfg.pixels, iters, 10_000_019, max_depth, field.backend)
        first = next(rays, None)
        if first is None:
            return T_wc.detach()
        inputs = BAInputs.make(batch, base, free, packed, first, optimize_poses, self._graphs_on(dev))
        with _guarded(self, field) as finite:
            step = self._ba_step("local", [(field, 0, cfg.pixels)], inputs)
            steps = [opt] + ([self._pose_optimizer(step.delta, cfg.lr_pose)] if optimize_poses else [])
            for ray in itertools.chain([first], rays):
                loss = step(ray)
                if self.loss_cfg.smooth > 0:        # eager: its regions come from the host generator
                    s = self.loss_cfg.smooth * smoothness(field, self.loss_cfg, self.gen)
                    s.backward()
                    loss = loss + s.detach()
                finite.step(loss, steps)
        with torch.no_grad():
            final = apply_delta(base, step.delta * free) if finite.ok else base
            if n_w and optimize_poses:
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
        poses_move = self.ba.optimize_poses
        batch = self.kfs.batch(ids)
        starts = batch.slot_starts(self.ba.pixels)
        spans = [(fields[s], starts[subs.index(s)], starts[len(subs) - subs[::-1].index(s)]) for s in dict.fromkeys(subs)]
        spans = [(f, a, b) for f, a, b in spans if b > a]                   # (field, its rays' slice)
        slot_of = {i: j for j, i in enumerate(ids)}
        packed = pack_matches(matches, slot_of, dev) if poses_move and self.ba.reprojection > 0 else None
        opts = [self.optimizer_for(f, self.ba.lr_map_scale) for f, _, _ in spans]
        rays = self._rays(batch, self.ba.pixels, self.ba.iters, 20_000_033, max_depth, spans[0][0].backend)
        first = next(rays, None)
        if first is None or not spans:
            return ids
        inputs = BAInputs.make(batch, base, free, packed, first, poses_move, self._graphs_on(dev))
        with _guarded(self, [f for f, _, _ in spans]) as finite:
            step = self._ba_step("global", spans, inputs)
            steps = opts + ([self._pose_optimizer(step.delta, self.ba.lr_pose)] if poses_move else [])
            for ray in itertools.chain([first], rays):
                finite.step(step(ray), steps)
        if finite.ok and poses_move:
            with torch.no_grad():
                self.kfs.poses[ids] = apply_delta(base, step.delta * free)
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
    """Steps optimisers after a backward and remembers, on the device, whether every loss was finite."""

    def __init__(self, device):
        self.bad, self.ok = torch.zeros((), dtype=torch.bool, device=device), True

    def step(self, loss: torch.Tensor, optimizers) -> None:
        """``loss`` (its gradients already in the parameters) noted; each of ``optimizers`` steps."""
        self.bad |= ~torch.isfinite(loss)
        for opt in optimizers:
            opt.step()


@contextlib.contextmanager
def _guarded(mapper: Mapper, fields):
    """Run an optimisation loop with the ops' value checks off (no host-device syncs); one check
    at the end: a non-finite loss restores the fields' parameters and drops their optimiser state."""
    fields = fields if isinstance(fields, list) else [fields]
    saved = [[p.detach().clone() for p in f.parameters()] for f in fields]
    finite = _Finite(saved[0][0].device)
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
