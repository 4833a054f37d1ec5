"""plgslam.SLAM: the system a user calls.

    slam = plgslam.SLAM(config)                 # or SLAM(config, intrinsics) for streaming
    result = slam.run(dataset)                  # trajectory, mesh, metrics
    pose = slam.track(rgb, depth, timestamp)    # one frame at a time

Modes (``SLAMConfig.mode``): sequential tracks and maps each frame in the caller's thread
(deterministic); threaded tracks in the caller's thread while a mapping thread maps the
frames queued behind it, tracking against a frozen copy of the active field.
"""
from __future__ import annotations

import contextlib
import copy
import io
import pathlib
import threading
import time
import warnings
import weakref
import zipfile
from dataclasses import dataclass, field as dc_field, replace

import numpy as np
import torch

from .config import SLAMConfig, load_config
from .features import match_pair, sift_features
from .field import TriplaneField
from .geometry import invert, orthonormalize
from .keyframes import KeyframeDatabase, backproject
from .mapper import Mapper
from .mesh import evaluate, extract_mesh, seen_bounds, seen_mask
from .submaps import StreamedBlend, Submap, SubmapManager
from .threads import MappingThread
from .tracker import Tracker, predict_pose


def mark_view(field, depth: torch.Tensor, K: torch.Tensor, T: torch.Tensor, generator, n: int = 20000) -> None:
    """Mark in ``field`` what the view (depth (H, W), intrinsics K, pose T_wc (4, 4)) observed: the
    surface points of ``n`` random rays and the free space between the camera and them."""
    field.mark_seen(backproject(depth, K, T, n, generator), origin=T[:3, 3])


@dataclass
class SLAMResult:
    timestamps: np.ndarray                 #: (N,)
    poses: np.ndarray                      #: (N, 4, 4) estimated T_wc
    mesh: object                           #: trimesh.Trimesh
    metrics: dict = dc_field(default_factory=dict)
    tracking_failures: list = dc_field(default_factory=list)   #: frame indices
    gt_poses: np.ndarray | None = None


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("config device='cuda' but no CUDA GPU is available; use device='cpu' or 'auto'")
    return dev


def _resolve_threaded(mode: str, device: torch.device) -> bool:
    """Whether SLAMConfig ``mode`` means the threaded mode on ``device``."""
    return mode == "threaded" or (mode == "auto" and device.type == "cuda")


def frozen_copy(field: TriplaneField) -> TriplaneField:
    """A copy of ``field`` that tracking may read while the mapper trains the original:
    its own tensors, no gradients."""
    params = list(field.parameters())
    grads = [p.grad for p in params]
    try:
        for p in params:                     # keep the gradients out of the copy
            p.grad = None
        with torch.no_grad():
            snap = copy.deepcopy(field)
    finally:
        for p, g in zip(params, grads):
            p.grad = g
    return snap.requires_grad_(False)


@dataclass
class _Frame:
    """One tracked frame on its way to mapping."""
    index: int
    rgb_u8: torch.Tensor                   #: (H, W, 3) uint8
    rgb: torch.Tensor                      #: (H, W, 3) float in [0, 1]
    depth: torch.Tensor                    #: (H, W) metres, 0 = missing
    timestamp: float
    max_depth: float                       #: the running maximum depth when it was tracked
    pose: torch.Tensor | None = None       #: (4, 4) tracked T_wc
    failure: str | None = None             #: why tracking failed (the pose is then the prediction)
    starts_map: bool = False               #: the first frame: it allocated the map

    def __str__(self) -> str:
        return f"frame {self.index}"


def _restore_device_generator(gen: torch.Generator, state: torch.Tensor) -> None:
    """Set ``gen`` to a saved state; a state saved from another kind of device (a CUDA run loaded
    on the CPU, or back) cannot continue its stream, so ``gen`` is seeded from it instead."""
    if state.numel() == gen.get_state().numel():
        gen.set_state(state)
    else:
        gen.manual_seed(int.from_bytes(bytes(state[:8].tolist()), "little") & (2**63 - 1))


def _intrinsics_tuple(intr):
    """(fx, fy, cx, cy, width, height) from an Intrinsics or a 6-sequence."""
    if hasattr(intr, "fx"):
        return float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width), int(intr.height)
    vals = tuple(intr)
    if len(vals) != 6:
        raise ValueError(f"intrinsics must be an Intrinsics or (fx, fy, cx, cy, width, height), got {intr!r}")
    return (*map(float, vals[:4]), int(vals[4]), int(vals[5]))


_STATE = "state.pt"                   #: the run's state in a checkpoint; the fields are submap-NNNN.pt
_SEEN_CHUNK = 1 << 18                 #: points per keyframe-visibility test when meshing


def _submap_member(i: int) -> str:
    return f"submap-{i:04d}.pt"


def _read_checkpoint(path: pathlib.Path):
    """(state, field_of): the run's state of a checkpoint, and i -> submap i's {"cells", "state"},
    read when asked for. Also reads the single-file checkpoints written before session 32."""
    with zipfile.ZipFile(path) as z:
        names = set(z.namelist())
    if _STATE not in names:                                   # torch.save of the whole state
        st = torch.load(path, map_location="cpu", weights_only=False)
        return st, lambda i: st["submaps"][i]

    def member(name):                  # one member's bytes at a time: 3-4x faster than reading through the zip
        with zipfile.ZipFile(path) as z:
            return torch.load(io.BytesIO(z.read(name)), map_location="cpu", weights_only=False)
    return member(_STATE), lambda i: member(_submap_member(i))


class SLAM:
    """Neural RGB-D SLAM (PLGSLAM).

    Args:
        config: :class:`SLAMConfig`, a YAML path, a preset name (``plgslam.config.preset_names()``),
            or None for the defaults.
        intrinsics: needed for :meth:`track`; :meth:`run` takes them from the dataset.
        overrides: ``["mapping.iters=20", ...]`` applied on top of ``config``.

    Call it from one thread. In threaded mode (``self.mode``) the map, keyframes and events
    lag behind :meth:`track` until :meth:`flush`; :meth:`run`, :meth:`mesh` and :meth:`save` flush.
    """

    def __init__(self, config=None, intrinsics=None, overrides=None):
        if config is None or isinstance(config, (str, pathlib.Path)):
            config = load_config(config, overrides)
        elif overrides:
            config = load_config(None, overrides, base=config)
        self.cfg: SLAMConfig = config
        self.device = _resolve_device(config.device)
        torch.manual_seed(config.seed)
        self.gen = torch.Generator().manual_seed(config.seed)
        self.submaps = SubmapManager(config.submaps, config.field, config.backend, self.device, self.gen)
        self.keyframes: KeyframeDatabase | None = None
        self.refs: list[tuple[int, torch.Tensor]] = []     # per frame: (keyframe id, T_kf^-1 T)
        self.timestamps: list[float] = []
        self.failures: list[int] = []
        self.max_depth = 1.0
        self.timings = {"track": 0.0, "map": 0.0, "global_ba": 0.0}
        self.phases: dict[str, list] = {}                   # mapping-side phase -> [seconds, calls]
        self.sift: dict[int, object] = {}                   # keyframe id -> SIFT features
        self.matches: dict[tuple[int, int], object] = {}   # (kf a, kf b) -> consistent matches
        self.events: list[tuple[int, str, int]] = []       # (frame, what happened, submap)
        self._kf_since_gba = 0
        self._finished_at: int | None = None           # frame count at the last finish()
        self.mode = "threaded" if _resolve_threaded(config.mode, self.device) else "sequential"
        self._mapping: MappingThread | None = None       # threaded: the mapping thread, started on frame 1
        self._view_lock = threading.Lock()              # guards refs and what the caller's thread reads:
        self._pending: dict[int, torch.Tensor] = {}     # threaded: tracked pose of every queued frame
        self._tail: dict[int, torch.Tensor] = {}        # threaded: poses of the two newest mapped frames
        self._kf_view: torch.Tensor | None = None       # threaded: keyframe poses (K, 4, 4) as last mapped
        self._track_field = None                        # threaded: frozen copy of the active field (or its fusion)
        self.intrinsics = None
        if intrinsics is not None:
            self._setup(intrinsics)

    # ---- set-up ------------------------------------------------------------------------
    def _setup(self, intrinsics):
        fx, fy, cx, cy, w, h = _intrinsics_tuple(intrinsics)
        self.intrinsics = (fx, fy, cx, cy, w, h)
        self.K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32, device=self.device)
        self.height, self.width = h, w
        c = self.cfg
        tr = c.field.truncation
        self.keyframes = KeyframeDatabase(self.K, h, w, self.device)
        self.tracker = Tracker(c.tracking, c.loss, c.render, tr, self.K, seed=c.seed)
        self.mapper = Mapper(c.mapping, c.loss, c.render, tr, self.keyframes, c.global_ba, seed=c.seed)

    @property
    def field(self) -> TriplaneField | None:
        """The active submap's field (None before the first frame)."""
        return self.submaps.field if len(self.submaps) else None

    def _bounds_of(self, depth, T_wc):
        pts = backproject(depth, self.K, T_wc, 20000, self.gen)
        if pts.shape[0] == 0:
            return None
        m = self.cfg.mapping.bounds_margin
        return pts.min(0).values - m, pts.max(0).values + m

    def _check_frame(self, rgb, depth):
        rgb, depth = np.asarray(rgb), np.asarray(depth)
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 of shape {(self.height, self.width, 3)}, got {rgb.dtype} {rgb.shape}")
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must have shape {(self.height, self.width)}, got {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth must be floating-point metres, got {depth.dtype} (divide raw sensor "
                             "values by the depth scale, e.g. 1000 or 5000)")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        valid = depth[depth > 0]
        if valid.size and float(np.median(valid)) > 20.0:
            warnings.warn(f"frame {self._frames_in()}: median depth {float(np.median(valid)):.0f} looks like "
                          "millimetres, not metres; dividing by 1000", stacklevel=3)
            depth = depth / 1000.0
        return (torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device),
                torch.from_numpy(depth).to(self.device))

    # ---- the per-frame loop ------------------------------------------------------------
    def track(self, rgb, depth, timestamp: float | None = None) -> np.ndarray:
        """Process one frame: rgb (H, W, 3) uint8, depth (H, W) metres (0 = missing).
        Returns the estimated pose T_wc (4, 4): after local BA in sequential mode, as tracked
        in threaded mode (mapping refines it later; see :meth:`trajectory`)."""
        if self.keyframes is None:
            raise RuntimeError("SLAM.track needs intrinsics: SLAM(config, intrinsics)")
        if self._mapping is not None:
            self._mapping.check()
        if self.mode == "threaded" and len(self.submaps):
            try:
                return self._track_threaded(self._new_frame(rgb, depth, timestamp))
            except KeyboardInterrupt:
                self._stop_mapping()
                raise
        frame = self._new_frame(rgb, depth, timestamp)
        i = frame.index
        t0 = time.perf_counter()
        if len(self.submaps) == 0:
            frame.pose, frame.starts_map = torch.eye(4, device=self.device), True
            self._start_map(frame.depth, frame.pose, i)
            self.tracker.observe(frame.rgb, frame.depth, frame.pose)
        else:
            poses = self.trajectory_tensors(last=2)
            self._track_pose(frame, self.field, poses)
        self.timings["track"] += time.perf_counter() - t0
        return self._map_frame(frame).detach().cpu().numpy().astype(np.float64)

    def _new_frame(self, rgb, depth, timestamp) -> _Frame:
        """The next frame on the device (checked); updates the running maximum depth."""
        rgb_u8, depth_t = self._check_frame(rgb, depth)
        i = self._frames_in()
        valid = depth_t[depth_t > 0]
        if valid.numel():
            self.max_depth = max(self.max_depth, float(valid.max()) * 1.1)
        return _Frame(i, rgb_u8, rgb_u8.float() / 255.0, depth_t, float(i if timestamp is None else timestamp),
                      self.max_depth)

    def _track_pose(self, frame: _Frame, field, poses: list[torch.Tensor]) -> None:
        """Set ``frame.pose`` by tracking against ``field`` from the prediction of ``poses``
        (the newest last); a failure keeps the prediction and records why."""
        cfg = self.cfg.tracking
        T_init = predict_pose(poses, cfg.const_velocity)
        if frame.index < cfg.warmup_frames:       # young map: converge further, without the SDF terms' bias
            self.tracker.cfg = replace(cfg, iters=cfg.warmup_iters, use_sdf_losses=False)
        try:
            res = self.tracker.track(field, frame.rgb, frame.depth, T_init, frame.max_depth)
        finally:
            self.tracker.cfg = cfg
        frame.pose = res.pose
        if res.failed:
            frame.failure = res.reason

    def _map_frame(self, frame: _Frame) -> torch.Tensor:
        """The mapping side of one tracked frame: failure record, submap update, keyframe and
        BA (:meth:`_map`), trajectory entry. Returns the final pose T_wc (4, 4)."""
        i, event = frame.index, None
        if frame.failure is not None:             # the pose is the constant-velocity prediction
            self.failures.append(i)
            self.events.append((i, f"tracking failed: {frame.failure}", self.submaps.active))
        if not frame.starts_map:
            t0 = time.perf_counter()
            event = self._update_submaps(frame.depth, frame.pose, i)
            self.timings["map"] += time.perf_counter() - t0
        T = self._map(i, frame.rgb_u8, frame.rgb, frame.depth, frame.pose, event, frame.max_depth)
        return self._record(frame, T)

    def _record(self, frame: _Frame, T: torch.Tensor) -> torch.Tensor:
        """Append ``frame``'s trajectory entry: its pose relative to the newest keyframe."""
        ref = len(self.keyframes) - 1
        T = orthonormalize(T)
        entry = (ref, orthonormalize(invert(self.keyframes.poses[ref]) @ T))
        with self._view_lock:
            self.refs.append(entry)
            self.timestamps.append(frame.timestamp)
            if self.mode == "threaded":
                self._publish_poses(frame.index)
        return T

    def _frames_in(self) -> int:
        """Frames given to :meth:`track` so far (mapped or queued)."""
        with self._view_lock:
            return len(self.refs) + len(self._pending)

    # ---- threaded mode -------------------------------------------------------------------
    def _track_threaded(self, frame: _Frame) -> np.ndarray:
        """Track ``frame`` against the frozen field and queue it for the mapping thread."""
        if self._mapping is None:
            self._start_mapping()
        t0 = time.perf_counter()
        with self._view_lock:
            field, known = self._track_field, {**self._tail, **self._pending}
        poses = [known[j] for j in range(max(0, frame.index - 2), frame.index)]
        self._track_pose(frame, field, poses)
        self.timings["track"] += time.perf_counter() - t0
        T = orthonormalize(frame.pose)
        with self._view_lock:
            self._pending[frame.index] = T
        self._mapping.put(frame)
        return T.detach().cpu().numpy().astype(np.float64)

    def _start_mapping(self) -> None:
        """Threaded mode (mapping idle): the tracker's view of the map, then the mapping thread."""
        self._refresh_track_field()
        with self._view_lock:
            self._publish_poses()
        self._mapping = MappingThread(self._map_queued, self.cfg.mapping_queue)
        weakref.finalize(self, self._mapping.stop, False)

    def _map_queued(self, frame: _Frame) -> None:
        """Mapping thread: map one queued frame, then refresh the tracker's field if the map changed."""
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            before = self._map_version()
            self._map_frame(frame)
            if frame.index % self.cfg.mapping.every == 0 or self._map_version() != before:
                with self._phase("refresh"):
                    self._refresh_track_field()

    def _map_version(self) -> tuple:
        """Changes whenever the active field may have: training steps, submap events, growth."""
        return self.mapper.step, len(self.events), tuple(self.field.features.shape)

    def _refresh_track_field(self) -> None:
        snap = frozen_copy(self.field)
        with self._view_lock:
            self._track_field = snap

    def _publish_poses(self, mapped: int | None = None) -> None:
        """(Holding the view lock.) Frame ``mapped`` leaves the queue; the caller's thread gets
        the keyframe poses and the current poses T_wc (4, 4) of the two newest mapped frames."""
        self._pending.pop(mapped, None)
        self._kf_view = self.keyframes.poses.clone()
        n = len(self.refs)
        self._tail = {j: self._kf_view[k] @ rel for j, (k, rel) in enumerate(self.refs[-2:], start=max(0, n - 2))}

    def _stop_mapping(self) -> None:
        """End the mapping thread after the frame in hand; frames still queued are dropped, so
        the next :meth:`track` is frame ``len(refs)`` (what a checkpoint resumes from)."""
        if self._mapping is None:
            return
        self._mapping.stop()
        self._mapping = None
        with self._view_lock:
            self._pending.clear()

    def _wait_idle(self) -> None:
        if self._mapping is not None:
            self._mapping.wait_idle()

    def flush(self) -> None:
        """Wait until every tracked frame is mapped (threaded mode; sequential: nothing to do).
        Raises :class:`~plgslam.threads.MappingThreadError` if the mapping thread failed."""
        if self._mapping is not None:
            self._mapping.flush()

    def close(self) -> None:
        """:meth:`flush`, then end the mapping thread (a later :meth:`track` starts another)."""
        self.flush()
        self._stop_mapping()

    def _start_map(self, depth, T, i):
        if not bool((depth > 0).any()):
            raise ValueError(f"frame {i}: the first frame has no valid depth; cannot start the map")
        if self.cfg.submaps.enabled:
            self.submaps.allocate(T[:3, 3])
        else:                                    # one map over the observed bounds, grown later
            bounds = self._bounds_of(depth, T)
            if bounds is None:
                raise ValueError(f"frame {i}: the first frame has no valid depth; cannot start the map")
            f = TriplaneField(*[b.cpu() for b in bounds], self.cfg.field, self.cfg.backend, generator=self.gen)
            self.submaps.submaps.append(Submap(f.to(self.device), T[:3, 3].cpu().double(), float("inf")))
            self.submaps.active = 0
        self.events.append((i, "allocated", self.submaps.active))

    @contextlib.contextmanager
    def _phase(self, name: str):
        """Add the wall time of the block to ``self.phases[name]`` (seconds, calls). On a GPU the
        time of queued kernels lands in the phase that waits for them (e.g. local BA's final check)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._add_phase(name, time.perf_counter() - t0)

    def _add_phase(self, name: str, seconds: float) -> None:
        acc = self.phases.setdefault(name, [0.0, 0])
        acc[0] += seconds
        acc[1] += 1

    def _update_submaps(self, depth, T, i):
        """Switch/allocate submaps (progressive mode), then grow the active map to the points
        the frame observes (a submap up to ``submaps.max_margin`` beyond its core)."""
        event = None
        if self.cfg.submaps.enabled:
            old = self.submaps.field
            event = self.submaps.update(T[:3, 3])
            if event is not None:
                self.mapper.forget(old)
                self.events.append((i, event, self.submaps.active))
        self._grow_active(depth, T)
        return event

    def _grow_active(self, depth, T) -> None:
        bounds = self._bounds_of(depth, T)
        if bounds is None:
            return
        lo, hi = (b.cpu().double() for b in bounds)
        s = self.submaps.submaps[self.submaps.active]
        reach = s.half + self.cfg.submaps.max_margin
        t0 = time.perf_counter()
        grew = s.field.grow(*self._with_slack(s.field, lo, hi, reach if self.cfg.submaps.enabled else None, s.centre))
        if grew:
            s.field.to(self.device)
            self.mapper.carry_over(s.field)
        self._add_phase("grow" if grew else "grow_check", time.perf_counter() - t0)

    def _with_slack(self, field, lo, hi, reach, centre):
        """The box to grow ``field`` to for observed bounds [lo, hi] (CPU float64): each side that
        leaves the box goes ``mapping.grow_slack`` further, so that the box grows in few, larger
        steps (each growth re-creates the planes and the tracker's CUDA graph); within ``reach``
        of ``centre`` when given."""
        slack = self.cfg.mapping.grow_slack
        cur_lo, cur_hi = field.box
        lo, hi = torch.where(lo < cur_lo, lo - slack, lo), torch.where(hi > cur_hi, hi + slack, hi)
        if reach is not None:
            lo, hi = torch.maximum(lo, centre - reach), torch.minimum(hi, centre + reach)
        return lo, hi

    def _add_keyframe(self, i, rgb_u8, depth, T) -> int:
        kf = self.keyframes.add(i, rgb_u8, depth, T, submap=self.submaps.active)
        if self.cfg.global_ba.reprojection > 0:
            self.sift[kf] = sift_features(rgb_u8.cpu().numpy(), depth.cpu().numpy(), self.cfg.global_ba.sift_features)
            self._match_pairs([(prev, kf) for prev in range(max(0, kf - 2), kf)])
        self._kf_since_gba += 1
        return kf

    def _map(self, i, rgb_u8, rgb_f, depth, T, event, max_depth):
        """Keyframe selection, new-submap training, local BA and global BA for frame ``i``."""
        t1 = time.perf_counter()
        mc, c = self.cfg.mapping, self.cfg
        kf_id = -1
        if i % mc.keyframe_every == 0 or event is not None:
            with self._phase("keyframe"):
                kf_id = self._add_keyframe(i, rgb_u8, depth, T)
        active = self.submaps.active
        candidates = [k for k, f in enumerate(self.keyframes.frames) if f.submap == active and k != kf_id]
        maps_now = i % mc.every == 0 or event is not None
        if event == "allocated":                 # train the new submap on overlapping frames first
            near = self._keyframes_in_active_box(kf_id)
            with self._phase("submap_init"):
                self.mapper.run(self.field, rgb_f, depth, T, c.submaps.init_iters, near[-c.submaps.init_frames:],
                                max_depth, optimize_poses=False)
        if maps_now:
            shared = ([k for k in self._keyframes_in_active_box(kf_id) if self.keyframes.frames[k].submap != active]
                      if c.submaps.shared_window else [])
            with self._phase("window"):
                window = self.mapper.select_window(depth, T, sorted(candidates + shared))
            iters = mc.first_iters if i == 0 else mc.iters
            with self._phase("local_ba"):
                T = self.mapper.run(self.field, rgb_f, depth, T, iters, window, max_depth,
                                    optimize_poses=i > 0 and mc.optimize_poses, current_kf=kf_id, matches=self.matches,
                                    fixed_kfs=set(shared))
        if kf_id >= 0:
            self.keyframes.poses[kf_id] = orthonormalize(T)
        if maps_now:
            with self._phase("mark_seen"):
                mark_view(self.field, depth, self.K, T, self.gen)
        t2 = time.perf_counter()
        self.timings["map"] += t2 - t1
        g = c.global_ba
        if g.enabled and len(self.keyframes) > 2 and (self._kf_since_gba >= g.every_keyframes or event is not None):
            self.global_ba(max_depth)
            if kf_id >= 0:
                T = self.keyframes.poses[kf_id].clone()
            self.timings["global_ba"] += time.perf_counter() - t2
        return T

    def global_ba(self, max_depth: float | None = None) -> None:
        """One global BA call: keyframes drawn from the whole database, their poses and the
        submaps they see (moved to the device for it, then back) optimised jointly."""
        max_depth = self.max_depth if max_depth is None else max_depth
        g, active = self.cfg.global_ba, self.submaps.active
        ids = self.mapper.global_keyframes(g.max_submaps)
        subs = {self.keyframes.frames[k].submap for k in ids}      # only these come to the device
        fields = {s: self.submaps.submaps[s].field.to(self.device) for s in subs}
        self.mapper.global_ba(fields, max_depth, self.matches, ids=ids)
        for s in subs:
            if s != active:
                self.mapper.forget(fields[s])
        self.submaps.release()
        self._kf_since_gba = 0

    def _match_pairs(self, pairs) -> None:
        """SIFT matches of keyframe ``pairs`` not yet matched, for the reprojection term."""
        if self.cfg.global_ba.reprojection <= 0:
            return
        K = self.K.cpu().double().numpy()
        for a, b in pairs:
            if (a, b) not in self.matches and (b, a) not in self.matches:
                self.matches[(a, b)] = match_pair(self.sift[a], self.sift[b], K)

    def _keyframes_in_active_box(self, exclude: int) -> list[int]:
        """Keyframes (of any submap, but ``exclude``) whose camera lies in the active submap's
        core widened by ``submaps.margin``: the frames that overlap it."""
        s = self.submaps.submaps[self.submaps.active]
        if not len(self.keyframes) or not self.cfg.submaps.enabled:
            return []
        centres = self.keyframes.poses[:, :3, 3].detach().cpu().double()           # one copy, not one per keyframe
        inside = ((centres - s.centre).abs() <= s.half + self.cfg.submaps.margin).all(-1).tolist()
        return [k for k, ok in enumerate(inside) if ok and k != exclude]

    def trajectory_tensors(self, last: int | None = None) -> list[torch.Tensor]:
        """Current pose of every mapped frame (or of the ``last`` ones): its keyframe's
        (possibly refined) pose times the relative pose it was tracked with."""
        refs = self.refs if last is None else self.refs[-last:]
        return [self.keyframes.poses[k] @ rel for k, rel in refs]

    def trajectory(self) -> np.ndarray:
        """(N, 4, 4) estimated T_wc of every frame so far (in threaded mode: the mapped frames,
        then the tracked poses of those still queued)."""
        with self._view_lock:
            if not self.refs:
                return np.zeros((0, 4, 4))
            kf = self.keyframes.poses if self._mapping is None else self._kf_view
            poses = [kf[k] @ rel for k, rel in self.refs] + [self._pending[j] for j in sorted(self._pending)]
        return torch.stack(poses).cpu().numpy().astype(np.float64)

    # ---- whole sequences -----------------------------------------------------------------
    def run(self, dataset, max_frames: int | None = None, progress=None) -> SLAMResult:
        """Run on every frame of ``dataset`` (an RGBDDataset); returns a :class:`SLAMResult`."""
        if self.keyframes is None:
            self._setup(dataset.intrinsics)
        n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
        for i in range(self._frames_in(), n):
            frame = dataset[i]
            self.track(frame.rgb, frame.depth, frame.timestamp)
            if progress is not None:
                progress(i, n, self)
        self.finish()
        gt = dataset.gt_poses() if getattr(dataset, "has_gt", False) else None
        return SLAMResult(np.array(self.timestamps), self.trajectory(), self.mesh(), {},
                          list(self.failures), None if gt is None else np.asarray(gt)[:n])

    def finish(self) -> None:
        """After the last frame (:meth:`run` calls it; a stream's caller may): every frame
        mapped, then ``global_ba.final_rounds`` global BA calls over the whole keyframe database,
        which train the maps further where mapping ran few iterations and refine the keyframe
        poses. Once per frame count: called again without new frames, it does nothing."""
        g = self.cfg.global_ba
        self.flush()
        n = self._frames_in()
        if not g.enabled or g.final_rounds == 0 or self.keyframes is None or len(self.keyframes) <= 2 \
                or self._finished_at == n:
            return
        t0 = time.perf_counter()
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            self._final_mapping()
            for _ in range(g.final_rounds):
                self.global_ba()
            if self._mapping is not None:          # threaded: tracking goes on from the refined map
                self._refresh_track_field()
                with self._view_lock:
                    self._publish_poses()
        self._finished_at = n
        self.timings["final_ba"] = self.timings.get("final_ba", 0.0) + time.perf_counter() - t0

    def _final_mapping(self) -> None:
        """``mapping.final_iters`` iterations of the active map, poses fixed, ``mapping.iters`` a
        window of up to ``mapping.window`` keyframes drawn at random among its own: the youngest
        submap has had the fewest iterations when the run ends. Part of :meth:`finish` (so only
        where the final global BA runs; its time counts in ``timings["final_ba"]``)."""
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
            self.mapper.run(self.field, rgb, depth, self.keyframes.poses[last], min(mc.iters, mc.final_iters - done),
                            sorted(window), self.max_depth, optimize_poses=False)

    # ---- outputs -------------------------------------------------------------------------
    def mesh(self, voxel: float | None = None, submap: int | None = None):
        """Mesh (trimesh) of all submaps fused by IDW (or of one ``submap``), limited to
        space seen by a keyframe and observed by a submap (an untrained field's zero level
        set is no surface). Several submaps are blended one at a time (:class:`StreamedBlend`),
        so meshing holds one of them in memory, not all."""
        import trimesh
        self.flush()
        if self.field is None:
            return trimesh.Trimesh()
        ids = list(range(len(self.submaps))) if submap is None else [submap]
        lo = torch.stack([self.submaps.submaps[i].lo for i in ids]).min(0).values
        hi = torch.stack([self.submaps.submaps[i].hi for i in ids]).max(0).values
        with torch.no_grad():
            if len(ids) == 1:                  # on the device, in chunks
                f, chunk, lo, hi = self.submaps.fused(ids), 65536, lo.to(self.device), hi.to(self.device)
                rgb = lambda p: f(p)[1]        # noqa: E731
            else:                              # on the CPU, all points at once, one submap at a time
                f, chunk = StreamedBlend(self.submaps, ids), None
                rgb = f.rgb
            tr, voxel = self.cfg.field.truncation, voxel or self.cfg.mesh.voxel
            mask_fn, within = None, None
            if self.cfg.mesh.visibility:         # the lattice only where a keyframe saw
                mask_fn, within = (lambda p: self._visible(f, p, tr)), seen_bounds(self.keyframes, tr, 2 * voxel)
            mesh = extract_mesh(f.sdf, rgb, lo, hi, voxel, mask_fn, chunk, within)
        self.submaps.release()
        return mesh

    def _visible(self, fused, p: torch.Tensor, truncation: float) -> torch.Tensor:
        """(M,) bool: points where the fusion is carried by submaps that saw a surface there
        (``mesh.surface_share``; with 0, points some submap observed) and that some keyframe saw
        (the keyframe test, the costly one, only where the first holds). A zero crossing in space
        that was only crossed by rays, or at the edge of what a submap saw, is no observed surface."""
        share = self.cfg.mesh.surface_share
        ok = fused.surface_share(p) >= share if share > 0 else fused.is_observed(p)
        ok = ok.to(p.device)
        if bool(ok.any()):
            ok[ok.clone()] = evaluate(lambda q: seen_mask(q.to(self.device), self.keyframes, truncation),
                                      p[ok], _SEEN_CHUNK).to(p.device)
        return ok

    # ---- checkpoints -----------------------------------------------------------------------
    def state_dict(self, fields: bool = True) -> dict:
        """Everything needed to continue the run exactly (CPU tensors, numpy, plain Python);
        ``fields=False``: without the submaps' fields (:meth:`save` writes them one by one).
        In threaded mode it first waits for the mapping thread to map the queued frames."""
        from .config import to_dict
        self._wait_idle()
        cpu = lambda t: t.detach().cpu()  # noqa: E731
        active = self.field
        optim = []
        if active is not None:
            optim = [(k[2], opt.state_dict()) for k, (opt, _) in self.mapper.optimizers.items()
                     if k[:2] == (id(active), id(active.features))]    # not those of planes since grown
        return {
            "version": 1, "config": to_dict(self.cfg), "intrinsics": self.intrinsics,
            "submaps": [{**(s.saved_state() if fields else {}), "centre": s.centre, "half": s.half}
                        for s in self.submaps.submaps],
            "active": self.submaps.active,
            "keyframes": [(k.frame, cpu(k.rgb), cpu(k.depth_mm), k.submap) for k in self.keyframes.frames]
            if self.keyframes is not None else [],
            "kf_poses": cpu(self.keyframes.poses) if self.keyframes is not None else None,
            "refs": [(k, cpu(rel)) for k, rel in self.refs], "timestamps": list(self.timestamps),
            "failures": list(self.failures), "max_depth": self.max_depth, "timings": dict(self.timings),
            "events": list(self.events), "sift": self.sift, "matches": self.matches,
            "kf_since_gba": self._kf_since_gba, "finished_at": self._finished_at,
            "rng": {"slam": self.gen.get_state(), "torch": torch.get_rng_state(),
                    "tracker": self.tracker.gen.get_state() if self.keyframes is not None else None,
                    "mapper": self.mapper.gen.get_state() if self.keyframes is not None else None,
                    "mapper_rays": self.mapper.dgen.get_state() if self.keyframes is not None else None},
            "steps": (self.tracker.step, self.mapper.step) if self.keyframes is not None else (0, 0),
            "optim": optim,
        }

    def save(self, path) -> None:
        """Write a checkpoint atomically (a crash while saving keeps the previous one): a zip of the
        run's state and of each submap's field, written one after the other (a spilled one copied
        from its file), so that saving holds no more in memory than the run itself."""
        path = pathlib.Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            with z.open(_STATE, "w", force_zip64=True) as f:
                torch.save(self.state_dict(fields=False), f)
            for i, s in enumerate(self.submaps.submaps):
                if s.in_memory:
                    with z.open(_submap_member(i), "w", force_zip64=True) as f:
                        torch.save(s.saved_state(), f)
                else:
                    z.write(s.path, _submap_member(i))
        tmp.replace(path)

    @classmethod
    def load(cls, path, overrides=None) -> "SLAM":
        """A SLAM restored from :meth:`save`; ``overrides`` may change e.g. the device."""
        from .config import SLAMConfig, merge
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        try:
            st, field_of = _read_checkpoint(path)
        except Exception as e:  # noqa: BLE001 - a truncated or foreign file
            raise ValueError(f"checkpoint {path} cannot be read: {e}") from None
        cfg = load_config(None, overrides, base=merge(SLAMConfig(), st["config"]))
        slam = cls(cfg)
        if st["intrinsics"] is None:
            return slam
        slam._setup(st["intrinsics"])
        slam.submaps.active = st["active"]
        for i, sm in enumerate(st["submaps"]):
            saved = field_of(i)
            f = TriplaneField.from_state(saved["cells"], saved["state"], cfg.field, cfg.backend)
            slam.submaps.submaps.append(Submap(f, sm["centre"], sm["half"]))
            if i != st["active"]:
                slam.submaps.put_away(i)          # one at a time to host memory, or with submaps.spill to its file
        slam.submaps.field.to(slam.device)
        kfs = slam.keyframes
        from .keyframes import Keyframe
        kfs.frames = [Keyframe(fr, rgb.to(slam.device), d.to(slam.device), sub) for fr, rgb, d, sub in st["keyframes"]]
        kfs.poses = st["kf_poses"].to(slam.device)
        slam.refs = [(k, rel.to(slam.device)) for k, rel in st["refs"]]
        slam.timestamps, slam.failures = st["timestamps"], st["failures"]
        slam.max_depth, slam.timings, slam.events = st["max_depth"], st["timings"], st["events"]
        slam.sift, slam.matches, slam._kf_since_gba = st["sift"], st["matches"], st["kf_since_gba"]
        slam._finished_at = st.get("finished_at")
        slam.gen.set_state(st["rng"]["slam"])
        torch.set_rng_state(st["rng"]["torch"])
        slam.tracker.gen.set_state(st["rng"]["tracker"])
        slam.mapper.gen.set_state(st["rng"]["mapper"])
        if st["rng"].get("mapper_rays") is not None:
            _restore_device_generator(slam.mapper.dgen, st["rng"]["mapper_rays"])
        slam.tracker.step, slam.mapper.step = st["steps"]
        for scale, sd in st["optim"]:
            slam.mapper._optimizer_for(slam.field, scale).load_state_dict(sd)
        return slam
