"""plgslam.SLAM: the system a user calls.

    slam = plgslam.SLAM(config)                 # or SLAM(config, intrinsics) for streaming
    result = slam.run(dataset)                  # trajectory, mesh, metrics
    pose = slam.track(rgb, depth, timestamp)    # one frame at a time

Modes (``SLAMConfig.mode``): sequential tracks and maps each frame in the caller's thread
(deterministic); threaded tracks in the caller's thread while a mapping thread maps the
frames queued behind it, tracking against a frozen copy of the active field
(:class:`~plgslam.threads.TrackingView`). The mapping side of a frame is
:class:`~plgslam.mapping.MappingStage`'s; tracking is :class:`~plgslam.tracker.Tracker`'s.
"""
from __future__ import annotations

import contextlib
import pathlib
import time
from dataclasses import dataclass, field as dc_field

import numpy as np
import torch

from .config import SLAMConfig, load_config, resolve_device, threaded_mode
from .datasets.base import intrinsics_tuple
from .field import TriplaneField
from .frames import Frame, FrameCheck
from .geometry import invert, orthonormalize
from .host_memory import reuse_freed_memory
from .host_threads import describe as describe_host_threads
from .mapping import MappingStage
from .mesh import mesh_submaps
from .submaps import SubmapManager
from .threads import TrackingView
from .tracker import Tracker


@dataclass
class SLAMResult:
    timestamps: np.ndarray                 #: (N,)
    poses: np.ndarray                      #: (N, 4, 4) estimated T_wc
    mesh: object                           #: trimesh.Trimesh
    metrics: dict = dc_field(default_factory=dict)
    tracking_failures: list = dc_field(default_factory=list)   #: frame indices
    gt_poses: np.ndarray | None = None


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
        self.device = resolve_device(config.device)
        self.host_memory = reuse_freed_memory() if config.reuse_host_memory else "host memory: allocator left as it is"
        self.host_threads = describe_host_threads()
        torch.manual_seed(config.seed)
        self.gen = torch.Generator().manual_seed(config.seed)
        self.submaps = SubmapManager(config.submaps, config.field, config.backend, self.device, self.gen,
                                     config.mapping.bounds_margin, config.mapping.grow_slack)
        self.stage: MappingStage | None = None          # the mapping side, made with the intrinsics
        self.keyframes, self.mapper = None, None         # the stage's keyframe database and mapper
        self.phases: dict[str, list] = {}               # mapping-side phase -> [seconds, calls]
        self.refs: list[tuple[int, torch.Tensor]] = []     # per frame: (keyframe id, T_kf^-1 T)
        self.timestamps: list[float] = []
        self.failures: list[int] = []
        self.max_depth = 1.0
        self.timings = {"track": 0.0, "map": 0.0, "global_ba": 0.0}
        self.events: list[tuple[int, str, int]] = []       # (frame, what happened, submap)
        self.finished_at: int | None = None            # frame count at the last finish()
        self.mode = "threaded" if threaded_mode(config.mode, self.device) else "sequential"
        self.view = TrackingView()                      # threaded: what the caller's thread tracks against
        self.resumable = True                           # between two frames: a checkpoint continues exactly
        self.intrinsics = None
        if intrinsics is not None:
            self.set_intrinsics(intrinsics)

    def set_intrinsics(self, intrinsics) -> None:
        """The camera: an Intrinsics or (fx, fy, cx, cy, width, height); makes the tracker and mapper."""
        fx, fy, cx, cy, w, h = intrinsics_tuple(intrinsics)
        self.intrinsics = (fx, fy, cx, cy, w, h)
        self.K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32, device=self.device)
        self.height, self.width = h, w
        c = self.cfg
        self.stage = MappingStage(c, self.K, h, w, self.device, self.gen, self.submaps, self.events, self.timings,
                                  self.phases)
        self.keyframes, self.mapper = self.stage.keyframes, self.stage.mapper
        self.tracker = Tracker(c.tracking, c.loss, c.render, c.field.truncation, self.K, seed=c.seed,
                               backend=c.backend)
        self.frames = FrameCheck(h, w, self.device)

    @property
    def depth_outliers(self) -> list[int]:
        """Frames whose depth was ignored as off in unit or scale (:class:`~plgslam.frames.FrameCheck`)."""
        return [] if self.stage is None else self.frames.outliers

    @property
    def field(self) -> TriplaneField | None:
        """The active submap's field (None before the first frame)."""
        return self.submaps.field if len(self.submaps) else None

    # ---- the per-frame loop ------------------------------------------------------------
    def track(self, rgb, depth, timestamp: float | None = None) -> np.ndarray:
        """Process one frame: rgb (H, W, 3) uint8, depth (H, W) metres (0 = missing).
        Returns the estimated pose T_wc (4, 4): after local BA in sequential mode, as tracked
        in threaded mode (mapping refines it later; see :meth:`trajectory`). If it raises,
        the run is no longer :attr:`resumable` (but for a KeyboardInterrupt in threaded mode)."""
        self.resumable = False
        T = self._track(rgb, depth, timestamp)
        self.resumable = True
        return T

    def _track(self, rgb, depth, timestamp) -> np.ndarray:
        if self.stage is None:
            raise RuntimeError("SLAM.track needs intrinsics: SLAM(config, intrinsics)")
        if self.view.worker is not None:
            self.view.worker.check()
        if self.mode == "threaded" and len(self.submaps):
            try:
                return self._track_threaded(self._new_frame(rgb, depth, timestamp))
            except KeyboardInterrupt:
                self.view.stop()                  # the frames not mapped are dropped: the run stands
                self.resumable = True             # after its last mapped frame, and may be saved
                raise
        frame = self._new_frame(rgb, depth, timestamp)
        t0 = time.perf_counter()
        if len(self.submaps) == 0:
            frame.pose, frame.starts_map = torch.eye(4, device=self.device), True
            self.stage.start(frame.index, frame.depth, frame.pose)
            self.tracker.observe(frame.rgb, frame.depth, frame.pose, frame.index)
        else:
            self._rebase_odometry()
            self.tracker.track_frame(frame, self.field, self.trajectory_tensors(last=2))
        self.timings["track"] += time.perf_counter() - t0
        return self._map_frame(frame).detach().cpu().numpy().astype(np.float64)

    def _rebase_odometry(self) -> None:
        """The odometry's reference frame at its pose as the bundle adjustments refined it."""
        f = self.tracker.reference_frame
        if f is not None and f < self.frames_in():
            self.tracker.rebase(self.view.pose(f, self.refs, self.keyframes.poses))

    def _new_frame(self, rgb, depth, timestamp) -> Frame:
        """The next frame on the device (checked); updates the running maximum depth."""
        i = self.frames_in()
        rgb, depth = self.frames.checked(rgb, depth)
        rgb_u8, depth_t = self.frames.tensors(rgb, self.frames.in_metres(depth, i))
        valid = depth_t[depth_t > 0]
        if valid.numel():
            self.max_depth = max(self.max_depth, float(valid.max()) * 1.1)
        return Frame(i, rgb_u8, rgb_u8.float() / 255.0, depth_t, float(i if timestamp is None else timestamp),
                      self.max_depth)

    def _map_frame(self, frame: Frame) -> torch.Tensor:
        """The mapping side of one tracked frame, then its trajectory entry; its final T_wc (4, 4)."""
        if frame.failure is not None:             # the pose is the constant-velocity prediction
            self.failures.append(frame.index)
        return self._record(frame, self.stage.map_frame(frame))

    def _record(self, frame: Frame, T: torch.Tensor) -> torch.Tensor:
        """Append ``frame``'s trajectory entry: its pose relative to the newest keyframe."""
        ref = len(self.keyframes) - 1
        T = orthonormalize(T)
        entry = (ref, orthonormalize(invert(self.keyframes.poses[ref]) @ T))
        with self.view.lock:
            self.refs.append(entry)
            self.timestamps.append(frame.timestamp)
            if self.mode == "threaded":
                self.view.publish(self.keyframes.poses, self.refs, frame.index)
        return T

    def frames_in(self) -> int:
        """Frames given to :meth:`track` so far (mapped or queued)."""
        with self.view.lock:
            return len(self.refs) + len(self.view.pending)

    # ---- threaded mode -------------------------------------------------------------------
    def _track_threaded(self, frame: Frame) -> np.ndarray:
        """Track ``frame`` against the frozen field and queue it for the mapping thread."""
        if self.view.worker is None:
            self.view.start(self, self._map_queued, self.cfg.mapping_queue, self.field, self.keyframes.poses, self.refs)
        t0 = time.perf_counter()
        field, poses = self.view.snapshot(frame.index)
        self._rebase_odometry()
        self.tracker.track_frame(frame, field, poses)
        self.timings["track"] += time.perf_counter() - t0
        T = orthonormalize(frame.pose)
        self.view.queue(frame.index, frame, T)
        return T.detach().cpu().numpy().astype(np.float64)

    def _map_queued(self, frame: Frame) -> None:
        """Mapping thread: map one queued frame, then refresh the tracker's field if the map changed."""
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            version = lambda: (self.mapper.step, len(self.events), tuple(self.field.features.shape))  # noqa: E731
            before = version()                     # changes whenever the active field may have
            self._map_frame(frame)
            if frame.index % self.cfg.mapping.every == 0 or version() != before:
                with self.stage.phase("refresh"):
                    self.view.refresh(self.field)

    def flush(self) -> None:
        """Wait until every tracked frame is mapped (threaded mode; sequential: nothing to do).
        Raises :class:`~plgslam.threads.MappingThreadError` if the mapping thread failed."""
        self.view.flush()

    def close(self) -> None:
        """:meth:`flush`, then end the mapping thread (a later :meth:`track` starts another)."""
        self.flush()
        self.view.stop()

    # ---- trajectory ------------------------------------------------------------------------
    def trajectory_tensors(self, last: int | None = None) -> list[torch.Tensor]:
        """Current pose of every mapped frame (or of the ``last`` ones): its keyframe's
        (possibly refined) pose times the relative pose it was tracked with."""
        refs = self.refs if last is None else self.refs[-last:]
        return [self.keyframes.poses[k] @ rel for k, rel in refs]

    def trajectory(self) -> np.ndarray:
        """(N, 4, 4) estimated T_wc of every frame so far (in threaded mode: the mapped frames,
        then the tracked poses of those still queued)."""
        return self.view.trajectory(self.refs, self.keyframes.poses if self.keyframes is not None else None)

    # ---- whole sequences -----------------------------------------------------------------
    def run(self, dataset, max_frames: int | None = None, progress=None, phases=None) -> SLAMResult:
        """Run on every frame of ``dataset`` (an RGBDDataset); returns a :class:`SLAMResult`.
        ``progress(i, n, slam)`` after each frame; ``phases(name, unit)`` gives the ``progress``
        callback of :meth:`finish` and :meth:`mesh` (or None)."""
        if self.stage is None:
            self.set_intrinsics(dataset.intrinsics)
        n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
        for i in range(self.frames_in(), n):
            frame = dataset[i]
            self.track(frame.rgb, frame.depth, frame.timestamp)
            if progress is not None:
                progress(i, n, self)
        phase = phases or (lambda name, unit: None)
        self.finish(phase("final global BA", "round"))
        gt = dataset.gt_poses() if dataset.has_gt else None
        return SLAMResult(np.array(self.timestamps), self.trajectory(), self.mesh(progress=phase("meshing", "pass")), {},
                          list(self.failures), None if gt is None else np.asarray(gt)[:n])

    def finish(self, progress=None) -> None:
        """After the last frame (:meth:`run` calls it; a stream's caller may): every frame
        mapped, then ``mapping.final_iters`` iterations of the youngest submap and
        ``global_ba.final_rounds`` global BA calls over the whole keyframe database, which train
        the maps further and refine the keyframe poses (their time: ``timings["final_ba"]``).
        Once per frame count: called again without new frames, it does nothing.
        ``progress(done, total)`` at the start and after each step (the final mapping, then each round)."""
        g = self.cfg.global_ba
        self.flush()
        n = self.frames_in()
        if not g.enabled or g.final_rounds == 0 or self.keyframes is None or len(self.keyframes) <= 2 \
                or self.finished_at == n:
            return
        t0 = time.perf_counter()
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            self.stage.finish(self.max_depth, progress)
            if self.view.worker is not None:          # threaded: tracking goes on from the refined map
                self.view.refresh(self.field)
                with self.view.lock:
                    self.view.publish(self.keyframes.poses, self.refs)
        self.finished_at = n
        self.timings["final_ba"] = self.timings.get("final_ba", 0.0) + time.perf_counter() - t0

    def mesh(self, voxel: float | None = None, submap: int | None = None, progress=None):
        """Mesh (trimesh) of all submaps fused by IDW (or of one ``submap``), limited to space seen
        by a keyframe and observed by a submap (an untrained field's zero level set is no surface).
        ``progress(done, total)`` as :func:`plgslam.mesh.mesh_submaps` says."""
        import trimesh
        self.flush()
        if self.field is None:
            return trimesh.Trimesh()
        ids = list(range(len(self.submaps))) if submap is None else [submap]
        return mesh_submaps(self.submaps, self.keyframes, self.cfg, ids, voxel or self.cfg.mesh.voxel, progress)

    # ---- checkpoints -----------------------------------------------------------------------
    def state_dict(self, fields: bool = True) -> dict:
        """Everything needed to continue the run exactly (:func:`plgslam.checkpoint.run_state`)."""
        from . import checkpoint
        return checkpoint.run_state(self, fields)

    def load_state_dict(self, st: dict, field_of=None) -> None:
        """Restore :meth:`state_dict` into this fresh SLAM (:func:`plgslam.checkpoint.restore`)."""
        from . import checkpoint
        checkpoint.restore(self, st, field_of)

    def save(self, path) -> None:
        """Write a checkpoint (:mod:`plgslam.checkpoint`): atomically (a crash or a full disk while
        saving keeps the previous one), a spilled submap copied from its file, so that saving holds
        no more in memory than the run itself."""
        from . import checkpoint
        checkpoint.save(self, path)

    @classmethod
    def load(cls, path, overrides=None, config_file=None, spill_dir=None) -> "SLAM":
        """A SLAM restored from :meth:`save`; ``config_file`` (YAML or preset) and ``overrides``
        change settings on top of the saved config, e.g. the device (not the field sizes);
        ``spill_dir``: the folder for the spill files of its frozen submaps. Loading runs no code
        from the file (:mod:`plgslam.checkpoint`); CheckpointError for a foreign or old file."""
        from . import checkpoint
        return checkpoint.load(cls, path, overrides, config_file, spill_dir)
