"""The mapping side of each tracked frame (PLGSLAM Sec. 3.3-3.4): submap switching and growth,
keyframe selection, new-submap training, local BA over a window of the active submap's keyframes,
global BA over the keyframe database, and the final training of the youngest submap."""
from __future__ import annotations

import contextlib
import time

import torch

from .config import SLAMConfig
from .geometry import orthonormalize
from .keyframes import KeyframeDatabase, backproject
from .mapper import Mapper
from .submaps import SubmapManager


def mark_view(field, depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor, generator, n: int = 20000) -> None:
    """Mark in ``field`` what the view (depth (H, W), intrinsics K, pose T_wc (4, 4)) observed: the
    surface points of ``n`` random rays and the free space between the camera and them."""
    field.mark_seen(backproject(depth, K, T, n, generator), origin=T[:3, 3])


class MappingStage:
    """Owns the keyframe database and the mapper; updates ``submaps`` for each tracked frame.

    Args:
        cfg: the run's configuration. K: (3, 3) intrinsics on ``device``; height, width: image size.
        generator: the run's CPU generator (ray and keyframe draws). events: the run's event list,
        appended (frame, what happened, submap). timings: the run's seconds per part, added to.
        phases: phase -> [seconds, calls], added to.
    """

    def __init__(self, cfg: SLAMConfig, K: torch.Tensor, height: int, width: int, device,
                 generator: torch.Generator, submaps: SubmapManager, events: list, timings: dict, phases: dict):
        self.cfg, self.K, self.device, self.gen = cfg, K, device, generator
        self.submaps, self.events, self.timings = submaps, events, timings
        self.keyframes = KeyframeDatabase(K, height, width, device)
        self.mapper = Mapper(cfg.mapping, cfg.loss, cfg.render, cfg.field.truncation, self.keyframes,
                             cfg.global_ba, seed=cfg.seed)
        self.phases = phases
        self.kf_since_gba = 0                  #: keyframes added since the last global BA

    @contextlib.contextmanager
    def phase(self, name: str):
        """Add the wall time of the block to ``phases[name]``. On a GPU the time of queued kernels
        lands in the phase that waits for them (e.g. local BA's final check)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add_phase(name, time.perf_counter() - t0)

    def add_phase(self, name: str, seconds: float) -> None:
        acc = self.phases.setdefault(name, [0.0, 0])
        acc[0] += seconds
        acc[1] += 1

    # ---- per frame --------------------------------------------------------------------------
    def start(self, i: int, depth: torch.Tensor, T: torch.Tensor) -> None:
        """Frame ``i`` (depth (H, W), pose T_wc (4, 4)) is the first: allocate the map."""
        self.submaps.start(depth, T, self.K, i)
        self.events.append((i, "allocated", self.submaps.active))

    def update_submaps(self, i: int, depth: torch.Tensor, T: torch.Tensor) -> str | None:
        """Switch or allocate submaps for frame ``i`` (progressive mode), then grow the active field
        to what it observes. Returns the submap event (None, 'reactivated', 'allocated')."""
        event = None
        if self.cfg.submaps.enabled:
            old = self.submaps.field
            event = self.submaps.update(T[:3, 3])
            if event is not None:
                self.mapper.forget(old)
                self.events.append((i, event, self.submaps.active))
        t0 = time.perf_counter()
        grew = self.submaps.grow(depth, T, self.K)
        if grew:
            self.mapper.carry_over(self.submaps.field)
        self.add_phase("grow" if grew else "grow_check", time.perf_counter() - t0)
        return event

    def map_frame(self, frame) -> torch.Tensor:
        """The mapping side of a tracked :class:`~plgslam.frames.Frame`: a tracking failure noted in
        the events, :meth:`update_submaps` (not for the first frame), then :meth:`map`."""
        i, event = frame.index, None
        if frame.failure is not None:             # the pose is the constant-velocity prediction
            self.events.append((i, f"tracking failed: {frame.failure}", self.submaps.active))
        if not frame.starts_map:
            t0 = time.perf_counter()
            event = self.update_submaps(i, frame.depth, frame.pose)
            self.timings["map"] += time.perf_counter() - t0
        return self.map(i, frame.rgb_u8, frame.rgb, frame.depth, frame.pose, event, frame.max_depth)

    def map(self, i, rgb_u8, rgb_f, depth, T, event, max_depth) -> torch.Tensor:
        """Keyframe selection, new-submap training, local BA and global BA for frame ``i``
        (rgb uint8 and float (H, W, 3), depth (H, W), tracked T_wc (4, 4)). Returns its pose after BA."""
        t1 = time.perf_counter()
        mc, c, field = self.cfg.mapping, self.cfg, self.submaps.field
        kf_id = -1
        if i % mc.keyframe_every == 0 or event is not None:
            with self.phase("keyframe"):
                kf_id = self._add_keyframe(i, rgb_u8, depth, T)
        active = self.submaps.active
        candidates = [k for k, f in enumerate(self.keyframes.frames) if f.submap == active and k != kf_id]
        maps_now = i % mc.every == 0 or event is not None
        if event == "allocated":                 # train the new submap on overlapping frames first
            near = self.keyframes_in_active_box(kf_id)
            with self.phase("submap_init"):
                self.mapper.run(field, rgb_f, depth, T, c.submaps.init_iters, near[-c.submaps.init_frames:],
                                max_depth, optimize_poses=False)
        if maps_now:
            shared = ([k for k in self.keyframes_in_active_box(kf_id) if self.keyframes.frames[k].submap != active]
                      if c.submaps.shared_window else [])
            with self.phase("window"):
                window = self.mapper.select_window(depth, T, sorted(candidates + shared))
            iters = mc.first_iters if i == 0 else mc.iters
            with self.phase("local_ba"):
                T = self.mapper.run(field, rgb_f, depth, T, iters, window, max_depth,
                                    optimize_poses=i > 0 and mc.optimize_poses, current_kf=kf_id,
                                    matches=self.keyframes.matches, fixed_kfs=set(shared))
        if kf_id >= 0:
            self.keyframes.poses[kf_id] = orthonormalize(T)
        if maps_now:
            with self.phase("mark_seen"):
                mark_view(field, depth, self.K, T, self.gen)
        t2 = time.perf_counter()
        self.timings["map"] += t2 - t1
        g = c.global_ba
        if g.enabled and len(self.keyframes) > 2 and (self.kf_since_gba >= g.every_keyframes or event is not None):
            self.global_ba(max_depth)
            if kf_id >= 0:
                T = self.keyframes.poses[kf_id].clone()
            self.timings["global_ba"] += time.perf_counter() - t2
        return T

    def _add_keyframe(self, i, rgb_u8, depth, T) -> int:
        g = self.cfg.global_ba
        moves_poses = g.optimize_poses or self.cfg.mapping.optimize_poses     # SIFT matches serve only them
        kf = self.keyframes.add(i, rgb_u8, depth, T, submap=self.submaps.active,
                                features=g.sift_features if g.reprojection > 0 and moves_poses else 0)
        self.kf_since_gba += 1
        return kf

    def keyframes_in_active_box(self, exclude: int) -> list[int]:
        """Keyframes (of any submap, but ``exclude``) whose camera lies in the active submap's
        core widened by ``submaps.margin``: the frames that overlap it."""
        if not len(self.keyframes) or not self.cfg.submaps.enabled:
            return []
        inside = self.submaps.inside_active(self.keyframes.poses[:, :3, 3])
        return [k for k, ok in enumerate(inside) if ok and k != exclude]

    # ---- global BA and the end of a run -----------------------------------------------------
    def global_ba(self, max_depth: float) -> None:
        """One global BA call: keyframes drawn from the whole database, their poses and the
        submaps they see (moved to the device for it, then back) optimised jointly."""
        g, active = self.cfg.global_ba, self.submaps.active
        ids = self.mapper.global_keyframes(g.max_submaps)
        subs = {self.keyframes.frames[k].submap for k in ids}      # only these come to the device
        fields = {s: self.submaps.submaps[s].field.to(self.device) for s in subs}
        self.mapper.global_ba(fields, max_depth, self.keyframes.matches, ids=ids)
        for s in subs:
            if s != active:
                self.mapper.forget(fields[s])
        self.submaps.release()
        self.kf_since_gba = 0

    def final_mapping(self, max_depth: float) -> None:
        """``mapping.final_iters`` iterations of the active map, poses fixed, ``mapping.iters`` a
        window of up to ``mapping.window`` keyframes drawn at random among its own: the youngest
        submap has had the fewest iterations when the run ends."""
        mc = self.cfg.mapping
        if mc.final_iters <= 0:
            return
        own = [k for k, f in enumerate(self.keyframes.frames) if f.submap == self.submaps.active]
        if not own:
            return
        for done in range(0, mc.final_iters, mc.iters):
            pick = torch.randperm(len(own), generator=self.gen)[:mc.window].tolist()
            last, *window = [own[j] for j in pick]
            rgb, depth = self.keyframes.image(last)
            self.mapper.run(self.submaps.field, rgb, depth, self.keyframes.poses[last],
                            min(mc.iters, mc.final_iters - done), sorted(window), max_depth, optimize_poses=False)

    def finish(self, max_depth: float, progress=None) -> None:
        """The end of a run: :meth:`final_mapping`, then ``global_ba.final_rounds`` global BA calls;
        ``progress(done, total)`` at the start and after each step."""
        rounds = self.cfg.global_ba.final_rounds
        steps = rounds + (self.cfg.mapping.final_iters > 0)
        if progress is not None:
            progress(0, steps)
        self.final_mapping(max_depth)
        if steps > rounds and progress is not None:
            progress(1, steps)
        for r in range(rounds):
            self.global_ba(max_depth)
            if progress is not None:
                progress(steps - rounds + r + 1, steps)
