"""Per-frame camera tracking: dense RGB-D odometry, then the rendering losses of a frozen map.

With ``tracking.odometry`` (the default) a frame is first aligned by :func:`plgslam.odometry.align`
from the constant-velocity prediction to the last odometry keyframe; ``refine_iters`` rendering-loss
iterations then start from that pose.
A degenerate or diverged alignment (see :meth:`Tracker._odometry`) is logged and the frame is
tracked by the rendering losses alone from the prediction, as is a frame with no reference.

The rendering-loss pose is the constant-velocity prediction updated by a minimal 6-vector (rotation about
the camera centre, translation); outlier pixels (depth error > k x median) are masked out.
With ``tracking.max_iters`` above ``iters``, further blocks of ``iters`` iterations follow, each
from the best pose of the last, while a block still moves the pose (:meth:`Tracker._still_moving`).
With ``tracking.cuda_graph`` on CUDA, two captured CUDA graphs are replayed for each frame: the
odometry's (pyramid and every Gauss-Newton step, :class:`~plgslam.graphs.OdometryGraph`) and the
rendering-loss optimisation's (every iteration's render, loss, gradient and Adam step,
:class:`TrackingGraph`): one launch each instead of hundreds of kernels. Each graph's first replay
is checked against eager execution; a failed capture or a mismatch turns graphs off with a warning.
"""
from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass, fields, replace

import torch

from . import ops
from .config import LossConfig, RenderConfig, TrackingConfig
from .geometry import apply_delta, invert, orthonormalize, rotation_angle
from .graphs import OdometryGraph, capture, graph_backend
from .losses import rendering_loss
from .odometry import Level, OdometryParams, OdometryResult, Pyramid, align_device, initial_scales, read_result
from .render import pixel_dirs, query_samples, rays_world, sample_depths

log = logging.getLogger(__name__)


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


def lr_scale(cfg: TrackingConfig, i: int) -> float:
    """The learning-rate factor of iteration ``i`` of a block: 1 at the first, ``lr_final`` at the last."""
    return cfg.lr_final ** (i / max(cfg.iters - 1, 1))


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
                 truncation: float, K: torch.Tensor, seed: int = 0, backend: str = "auto"):
        self.cfg, self.loss_cfg, self.render_cfg = cfg, loss_cfg, render_cfg
        self.truncation, self.K = truncation, K
        self.backend = backend                   #: kernel backend of the odometry (the field's ops carry their own)
        self.gen = torch.Generator().manual_seed(seed)
        self.step = 0
        self.graphs: dict = {}                   #: input shapes -> TrackingGraph (CUDA only)
        self.graph_error: str | None = None      #: why graphs were turned off (None: not tried or working)
        self.captures = 0                        #: CUDA graphs captured so far
        self.capture_s = 0.0                     #: seconds spent capturing them (warm-up included)
        self.graph_checked = False               #: a replay has matched eager execution
        self.blocks = 0                          #: blocks of ``iters`` iterations run so far (see max_iters)
        self.frames = 0                          #: frames given to :meth:`track`
        self.reference = None                    #: (Pyramid, T_wc (4, 4)): what the odometry aligns to
        self.reference_frame: int | None = None  #: the index of the frame that is the reference
        self.odometry_result: OdometryResult | None = None   #: the last frame's alignment (None: not run)
        self.odometry_graph: OdometryGraph | None = None     #: the captured odometry (CUDA only)
        self.odometry_graph_checked = False                  #: its replay has matched eager execution
        self.odometry_scales: torch.Tensor | None = None     #: (levels, 2) the odometry's noise scales, carried
        self.fallbacks: list[tuple[int, str]] = []   #: (frame count, why) of each odometry fallback

    def state_dict(self) -> dict:
        """What continues it exactly: the pixel generator, the counters, the fallbacks and the
        odometry's reference (its pyramid levels' tensors and pose), on the CPU."""
        ref = None
        if self.reference is not None:
            pyr, T = self.reference
            ref = ([[getattr(lv, f.name).cpu() for f in fields(Level)] for lv in pyr.levels], T.cpu())
        scales = None if self.odometry_scales is None else self.odometry_scales.cpu()
        return {"gen": self.gen.get_state(), "step": self.step, "frames": self.frames,
                "fallbacks": list(self.fallbacks), "reference": ref, "reference_frame": self.reference_frame,
                "odometry_scales": scales}

    def load_state_dict(self, st: dict) -> None:
        self.gen.set_state(st["gen"])
        self.step, self.frames, self.fallbacks = st["step"], st["frames"], list(st["fallbacks"])
        self.reference = None
        if st["reference"] is not None:
            levels, T = st["reference"]
            dev = self.K.device
            self.reference = (Pyramid([Level(*[t.to(dev) for t in lv]) for lv in levels]), T.to(dev))
        self.reference_frame = st.get("reference_frame")
        scales = st.get("odometry_scales")
        self.odometry_scales = None if scales is None else scales.to(self.K.device)

    def track(self, field, rgb: torch.Tensor, depth: torch.Tensor, T_init: torch.Tensor,
              max_depth: float) -> TrackResult:
        """Track one frame (rgb (H, W, 3) in [0, 1], depth (H, W) metres) from the prediction
        ``T_init`` (4, 4): dense odometry against the reference frame (``tracking.odometry``), then
        ``refine_iters`` rendering-loss iterations from its pose; where the odometry is off, has no
        reference, is degenerate or diverges, rendering-only tracking from the prediction."""
        cfg = self.cfg
        self.frames += 1
        h, w = depth.shape
        inner = depth[cfg.border:h - cfg.border, cfg.border:w - cfg.border]
        frac = float((inner > 0).float().mean()) if inner.numel() else 0.0
        if frac < cfg.min_valid_fraction:
            return TrackResult(T_init, float("nan"), True, f"only {frac:.1%} valid depth pixels")
        pyr, T_odo = self._odometry(rgb, depth, T_init) if cfg.odometry else (None, None)
        if T_odo is None:
            res = self._render_track(field, rgb, depth, T_init, T_init, max_depth)
        elif cfg.refine_iters == 0:
            res = TrackResult(T_odo, self.odometry_result.cost)
        else:
            self.cfg = replace(cfg, iters=cfg.refine_iters, max_iters=0)
            try:
                res = self._render_track(field, rgb, depth, T_odo, T_init, max_depth)
            finally:
                self.cfg = cfg
            if res.failed and "mapped" in res.reason:       # an unmapped view: the odometry's pose stands
                res = TrackResult(T_odo, self.odometry_result.cost)
        if pyr is not None and not res.failed:
            self._update_reference(pyr, res.pose, T_odo is None)
        return res

    def track_frame(self, frame, field, poses: list[torch.Tensor]) -> None:
        """Set ``frame.pose`` (a :class:`~plgslam.frames.Frame`) by :meth:`track` against ``field`` from
        the prediction of ``poses`` (the newest last); the first ``warmup_frames`` frames (a young map)
        run ``warmup_iters`` without the SDF terms' bias. A failure keeps the prediction and says why."""
        cfg = self.cfg
        T_init = predict_pose(poses, cfg.const_velocity)
        if frame.index < cfg.warmup_frames:
            self.cfg = replace(cfg, iters=cfg.warmup_iters, use_sdf_losses=False)
        reference = self.reference
        try:
            res = self.track(field, frame.rgb, frame.depth, T_init, frame.max_depth)
        finally:
            self.cfg = cfg
        if self.reference is not reference:
            self.reference_frame = frame.index
        frame.pose = res.pose
        if res.failed:
            frame.failure = res.reason

    def track_odometry(self, rgb: torch.Tensor, depth: torch.Tensor, T_pred: torch.Tensor) -> TrackResult:
        """Track one frame by the odometry alone against its keyframes, without a map (the
        front end of :meth:`track`); a fallback keeps the prediction ``T_pred`` (4, 4) and fails.
        The first frame (no keyframe yet) becomes the keyframe at ``T_pred``."""
        self.frames += 1
        first = self.reference is None
        pyr, T = self._odometry(rgb, depth, T_pred)
        if first:
            self.reference = (pyr, T_pred.detach().clone())
            return TrackResult(T_pred, float("nan"))
        res = TrackResult(T_pred, float("nan"), True, self.fallbacks[-1][1]) if T is None else \
            TrackResult(T, self.odometry_result.cost)
        self._update_reference(pyr, res.pose, T is None)
        return res

    def observe(self, rgb: torch.Tensor, depth: torch.Tensor, T_wc: torch.Tensor, index: int = 0) -> None:
        """Make frame ``index`` of known pose (e.g. the first) the odometry's reference."""
        if self.cfg.odometry:
            self.reference = (Pyramid.build(rgb, depth, self.K, len(self.cfg.odometry_iters)), T_wc.detach().clone())
            self.reference_frame = index

    def rebase(self, T_wc: torch.Tensor) -> None:
        """Move the odometry's reference frame to ``T_wc`` (4, 4), its pose as the bundle
        adjustments have refined it since it was tracked: later frames are aligned to it there."""
        if self.reference is not None:
            self.reference = (self.reference[0], T_wc.detach().to(self.reference[1]).clone())

    def odometry_params(self) -> OdometryParams:
        c = self.cfg
        return OdometryParams(iters=tuple(int(n) for n in c.odometry_iters), weight_photo=c.odometry_weight_photo,
                              huber_k=c.odometry_huber_k, depth_noise=c.odometry_depth_noise,
                              noise_floor=tuple(float(f) for f in c.odometry_noise_floor), max_dist=c.odometry_max_dist,
                              min_eig_ratio=c.odometry_min_eig_ratio, backend=self.backend)

    def _odometry(self, rgb: torch.Tensor, depth: torch.Tensor, T_pred: torch.Tensor):
        """(the frame's pyramid, T_wc (4, 4) by dense odometry from the prediction against the last
        keyframe). T_wc is None where there is no reference yet, or the alignment is degenerate or
        diverged (logged, and counted in :attr:`fallbacks`)."""
        self.odometry_result = None
        cfg = self.cfg
        if self.reference is None:
            return Pyramid.build(rgb, depth, self.K, len(cfg.odometry_iters)), None
        ref_pyr, T_wr = self.reference
        T_pred64 = T_pred.detach().double().cpu()
        T_wr64 = T_wr.double().cpu()
        pyr, packed = self._align(rgb, depth, ref_pyr, invert(T_wr64) @ T_pred64)
        res = self.odometry_result = read_result(packed, self.odometry_params())
        T, reason = None, None
        if res.degenerate:
            reason = f"degenerate view (eigenvalue ratio {res.eig_ratio:.1e}, {res.inliers} inliers)"
        elif res.inlier_fraction < cfg.odometry_min_inliers:
            reason = f"only {res.inlier_fraction:.0%} of the points associated"
        else:
            T = orthonormalize(T_wr64 @ res.T)
            step_t = float((T[:3, 3] - T_pred64[:3, 3]).norm())
            step_r = float(rotation_angle(T_pred64[:3, :3].T @ T[:3, :3]))
            if step_t > cfg.max_step_trans or step_r > cfg.max_step_rot:
                reason = f"diverged: {step_t:.2f} m / {step_r:.2f} rad from the prediction"
        if reason is not None:
            self.fallbacks.append((self.frames, reason))
            log.info("odometry falls back to rendering-only tracking: %s", reason)
            return pyr, None
        return pyr, T.to(T_pred)

    def _scales(self, n_levels: int, device) -> torch.Tensor:
        """The odometry's (n_levels, 2) noise scales, carried from frame to frame (started anew
        when the pyramid's depth or the device changes)."""
        sc = self.odometry_scales
        if sc is None or sc.shape[0] != n_levels or sc.device != torch.device(device):
            sc = self.odometry_scales = initial_scales(n_levels, device)
        return sc

    def _align(self, rgb, depth, ref: Pyramid, T0: torch.Tensor):
        """(the frame's pyramid, :func:`align_device`'s packed result) from the guess T_ref_cur
        ``T0`` (4, 4), replayed from an :class:`OdometryGraph` where possible."""
        params = self.odometry_params()
        scales = self._scales(len(params.iters), depth.device)
        if not (self.cfg.cuda_graph and depth.is_cuda and self.graph_error is None):
            pyr = Pyramid.build(rgb, depth, self.K, len(params.iters))
            return pyr, align_device(pyr, ref, T0, params, scales)
        before = scales.clone()
        try:
            g = self.odometry_graph
            if g is None or not g.fits(rgb, depth, ref, params):
                t0 = time.perf_counter()
                g = self.odometry_graph = OdometryGraph(rgb, depth, self.K, ref, params)
                self.captures += 1
                self.capture_s += time.perf_counter() - t0
            pyr, packed = g(rgb, depth, ref, T0, scales)
            if not self.odometry_graph_checked:        # once per tracker: the replay must match eager
                want = align_device(Pyramid.build(rgb, depth, self.K, len(params.iters)), ref, T0, params, before.clone())
                if not torch.allclose(packed[:16], want[:16], atol=1e-4):
                    raise RuntimeError(f"the odometry graph's pose disagrees with eager execution "
                                       f"({packed[:16].tolist()} vs {want[:16].tolist()})")
                self.odometry_graph_checked = True
            return pyr, packed
        except Exception as e:  # noqa: BLE001 - any capture failure: stay correct, run eagerly
            self.graph_error = f"{type(e).__name__}: {e}"
            self.graphs.clear()
            self.odometry_graph = None
            log.warning("tracking runs without CUDA graphs: %s", self.graph_error)
            scales.copy_(before)                       # the eager run starts where the replay did
            return self._align(rgb, depth, ref, T0)

    def _update_reference(self, pyr: Pyramid, T_wc: torch.Tensor, odometry_failed: bool) -> None:
        """The tracked frame becomes the odometry's keyframe when there is none, the odometry
        failed, or the camera moved more than ``odometry_keyframe_trans`` / ``_rot`` from it."""
        cfg = self.cfg
        if self.reference is not None and not odometry_failed:
            T_wr = self.reference[1]
            moved_t = float((T_wc[:3, 3] - T_wr[:3, 3]).norm())
            moved_r = float(rotation_angle(T_wr[:3, :3].T @ T_wc[:3, :3]))
            if moved_t < cfg.odometry_keyframe_trans and moved_r < cfg.odometry_keyframe_rot:
                return
        if self.odometry_graph is not None and pyr is self.odometry_graph.pyramid:
            pyr = pyr.clone()                          # the graph's buffers: the next replay overwrites them
        self.reference = (pyr, T_wc.detach().clone())

    def _render_track(self, field, rgb, depth, T_start, T_pred, max_depth) -> TrackResult:
        """Rendering-loss tracking from ``T_start`` (blocks of ``iters``, see ``max_iters``); a
        failure returns the prediction ``T_pred``, as does a result too far from it."""
        cfg = self.cfg
        uv = sample_pixels(depth, 4 * cfg.pixels, cfg.border, self.gen)
        ys, xs = uv[:, 1].long(), uv[:, 0].long()
        dirs = pixel_dirs(uv, self.K)
        o0, d0 = rays_world(T_start, dirs)
        known = torch.nonzero(field.is_seen(o0 + depth[ys, xs][:, None] * d0))[:, 0]   # rays ending in mapped space
        n_known = known.numel()
        if n_known < cfg.min_known_fraction * max(len(uv), 1):
            return TrackResult(T_pred, float("nan"), True, f"only {n_known / max(len(uv), 1):.1%} of the view is mapped")
        keep = known[torch.arange(cfg.pixels, device=known.device) % n_known]   # always cfg.pixels rays
        dirs, ys, xs = dirs[keep], ys[keep], xs[keep]
        obs_c, obs_d = rgb[ys, xs], depth[ys, xs]
        field.requires_grad_(False)
        try:
            with ops.trusted_inputs():           # no host-device syncs in the loop; the loss is checked after
                z = torch.stack([sample_depths(obs_d, self.render_cfg, seed=self.step + i, max_depth=max_depth,
                                               backend=field.backend) for i in range(cfg.iters)])   # (iters, R, K)
                self.step += cfg.iters
                T, loss_val = T_start, float("nan")
                for _ in range(max(1, -(-cfg.max_iters // cfg.iters))):   # blocks of cfg.iters
                    best_loss, best_delta = self.run_iterations(field, T, dirs, obs_c, obs_d, z)
                    self.blocks += 1
                    loss_val, *step = torch.cat([best_loss[None], best_delta]).tolist()   # one sync a block
                    if not math.isfinite(loss_val):
                        return TrackResult(T_pred, loss_val, True, "non-finite tracking loss")
                    T = apply_delta(T, best_delta)
                    if not self._still_moving(step):
                        break
        finally:
            field.requires_grad_(True)
        step_r, step_t = torch.stack([rotation_angle(T_pred[:3, :3].T @ T[:3, :3]),
                                      (T[:3, 3] - T_pred[:3, 3]).norm()]).tolist()
        if step_t > cfg.max_step_trans or step_r > cfg.max_step_rot:
            return TrackResult(T_pred, loss_val, True,
                               f"pose jumped {step_t:.2f} m / {step_r:.2f} rad from the prediction")
        return TrackResult(T, loss_val)

    def _still_moving(self, step) -> bool:
        """Whether a block's update (6 floats: rotation, translation) went at least half as far
        on some axis as Adam can in ``iters`` steps (about the step's ``lr`` each): the pose was still
        travelling, limited by the step size, not settled at an optimum."""
        cfg = self.cfg
        steps = sum(lr_scale(cfg, i) for i in range(cfg.iters))
        reach = [cfg.lr_rot * steps] * 3 + [cfg.lr_trans * steps] * 3
        return any(abs(v) >= 0.5 * r for v, r in zip(step, reach))

    def run_iterations(self, field, *inputs):
        """:meth:`optimise`, replayed from a CUDA graph where possible."""
        if not (self.cfg.cuda_graph and inputs[0].is_cuda and self.graph_error is None):
            return self.optimise(field, *inputs)
        try:
            graph = self._graph_for(field, inputs)
            out = graph(field, *inputs)
            if not self.graph_checked:                 # once per tracker: the replay must match eager
                self._check_replay(graph, inputs, out)
            return out
        except Exception as e:  # noqa: BLE001 - any capture failure: stay correct, run eagerly
            self.graph_error = f"{type(e).__name__}: {e}"
            self.graphs.clear()
            log.warning("tracking runs without CUDA graphs: %s", self.graph_error)
            return self.optimise(field, *inputs)

    def _check_replay(self, graph: TrackingGraph, inputs, out) -> None:
        """Raise if the first replay's result differs from an eager run on the same static field
        and inputs (beyond the reordering of the kernels' atomic sums)."""
        want = self.optimise(graph.field, *inputs)
        if not bool(torch.isfinite(want[0])):
            return                                     # nothing to compare on this frame
        if not (torch.allclose(out[0], want[0], rtol=1e-3, atol=1e-6)
                and torch.allclose(out[1], want[1], rtol=1e-2, atol=1e-5)):
            raise RuntimeError(f"the CUDA-graph replay disagrees with eager execution (loss {float(out[0]):.6g} "
                               f"vs {float(want[0]):.6g}, update {out[1].tolist()} vs {want[1].tolist()})")
        self.graph_checked = True

    def _graph_for(self, field, inputs) -> TrackingGraph:
        """The captured graph for these input shapes (captured now if new); all graphs are
        dropped when the field's structure changes (growth, another submap size)."""
        key = (self.cfg, *((tuple(x.shape), x.dtype) for x in inputs))
        if self.graphs and not next(iter(self.graphs.values())).fits(field):
            self.graphs.clear()
        if key not in self.graphs:
            static = next(iter(self.graphs.values())).field if self.graphs else None
            if len(self.graphs) >= 4:                            # a few shapes (benchmarks vary iters)
                self.graphs.pop(next(iter(self.graphs)))
            t0 = time.perf_counter()
            self.graphs[key] = TrackingGraph(self, field, *inputs, static_field=static)
            self.capture_s += time.perf_counter() - t0
        return self.graphs[key]

    def optimise(self, field, T_init, dirs, obs_c, obs_d, z):
        """Adam on the 6-vector update of ``T_init`` (4, 4) over rays dirs (R, 3) with observed
        colour (R, 3) and depth (R,), iteration i rendering at sample depths ``z[i]`` (R, K).
        Returns (lowest loss, its update (6,)), both on the device: the lowest loss is kept,
        not the last, as a late step may overshoot. No host-device sync (CUDA-graph safe)."""
        cfg, dev = self.cfg, obs_d.device
        delta = torch.zeros(6, device=dev, requires_grad=True)
        adam = _Adam(delta, ((slice(0, 3), cfg.lr_rot), (slice(3, 6), cfg.lr_trans)))
        best_loss = torch.full((), float("inf"), device=dev)
        best_delta = torch.zeros(6, device=dev)
        for i in range(cfg.iters):
            o, d = rays_world(apply_delta(T_init, delta), dirs)
            sdf, rgb = query_samples(field, o, d, z[i])
            with torch.no_grad():                   # the robust mask needs the rendered depth first
                err = (ops.composite(sdf, rgb, z[i], field.beta, backend=field.backend)[0] - obs_d).abs()
            mask = err < cfg.robust_k * err.median().clamp_min(1e-3)
            loss, _ = rendering_loss(sdf, rgb, z[i], field.beta, obs_c, obs_d, mask, self.loss_cfg, self.truncation,
                                     cfg.use_sdf_losses, field.backend)
            better = loss.detach() < best_loss      # NaN is never better
            best_delta = torch.where(better, delta.detach(), best_delta)
            best_loss = torch.where(better, loss.detach(), best_loss)
            (grad,) = torch.autograd.grad(loss, delta)
            adam.step(delta, grad, lr_scale(cfg, i))
        return best_loss, best_delta


class _Adam:
    """torch.optim.Adam's update (its single-tensor CPU path, step for step) on one tensor whose
    slices have their own learning rates, in tensor ops only (CUDA-graph safe).

    Args: groups: ((slice, lr), ...) covering the tensor."""

    def __init__(self, like: torch.Tensor, groups, betas=(0.9, 0.999), eps: float = 1e-8):
        self.groups, self.betas, self.eps, self.t = groups, betas, eps, 0
        self.m, self.v = torch.zeros_like(like), torch.zeros_like(like)

    @torch.no_grad()
    def step(self, p: torch.Tensor, grad: torch.Tensor, scale: float = 1.0) -> None:
        """One Adam step with every group's learning rate times ``scale``."""
        b1, b2 = self.betas
        self.t += 1
        self.m.lerp_(grad, 1 - b1)
        self.v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        denom = (self.v.sqrt() / (1 - b2 ** self.t) ** 0.5).add_(self.eps)
        for sl, lr in self.groups:
            p[sl].addcdiv_(self.m[sl], denom[sl], value=-lr * scale / (1 - b1 ** self.t))


class TrackingGraph:
    """:meth:`Tracker.optimise` captured as one CUDA graph over static copies of the field and
    the inputs; each call copies the field's tensors and the frame's inputs in, then replays.

    Captured for one field structure (planes, layout, decoders) and one input shape (see
    :meth:`fits`); graphs of one tracker share their static field (``static_field``)."""

    def __init__(self, tracker: Tracker, field, *inputs, static_field=None, warmup: int = 1):
        if static_field is None:
            static_field = copy.deepcopy(field).requires_grad_(False)
            for p in static_field.parameters():
                p.grad = None
            static_field.backend = graph_backend(field.backend)
        self.field = static_field
        self.inputs = [x.detach().clone() for x in inputs]
        self._copy_in(field, inputs)
        with ops.trusted_inputs():                   # value checks would sync: not allowed in a capture
            self.graph, self.outputs = capture(lambda: tracker.optimise(self.field, *self.inputs),
                                               torch.cuda.Stream(device=self.inputs[0].device), warmup)
        tracker.captures += 1

    @staticmethod
    def _tensors(field) -> list[torch.Tensor]:
        return [*field.parameters(), field.lo, field.hi, field.enc_lo, field.enc_hi]

    def fits(self, field, *inputs) -> bool:
        """Whether this graph can run ``field`` (and ``inputs``, if given): same shapes, layout, config."""
        return (field.layout == self.field.layout and field.cfg == self.field.cfg
                and all(a.shape == b.shape for a, b in zip(self._tensors(field), self._tensors(self.field)))
                and all(a.shape == b.shape and a.dtype == b.dtype for a, b in zip(inputs, self.inputs)))

    @torch.no_grad()
    def _copy_in(self, field, inputs) -> None:
        for dst, src in zip(self._tensors(self.field), self._tensors(field)):
            dst.copy_(src)
        for dst, src in zip(self.inputs, inputs):
            dst.copy_(src)

    def __call__(self, field, *inputs):
        """Run the captured optimisation on ``field`` and ``inputs`` (both must pass :meth:`fits`)."""
        self._copy_in(field, inputs)
        self.graph.replay()
        return tuple(x.clone() for x in self.outputs)
