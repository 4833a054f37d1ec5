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
import warnings
from dataclasses import dataclass, field as dc_field, replace

import numpy as np
import torch

from .config import SLAMConfig, load_config
from .datasets.base import Intrinsics
from .field import TriplaneField
from .geometry import invert, orthonormalize
from .mapping import MappingStage
from .mesh import mesh_submaps
from .submaps import SubmapManager
from .threads import TrackingView
from .tracker import Tracker, predict_pose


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


def _intrinsics_tuple(intr):
    """(fx, fy, cx, cy, width, height) from an Intrinsics or a 6-sequence."""
    if isinstance(intr, Intrinsics):
        return float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width), int(intr.height)
    vals = tuple(intr)
    if len(vals) != 6:
        raise ValueError(f"intrinsics must be an Intrinsics or (fx, fy, cx, cy, width, height), got {intr!r}")
    return (*map(float, vals[:4]), int(vals[4]), int(vals[5]))


DEPTH_OUTLIER = 10.0                  #: a frame whose median depth is this many times off the running median
                                      #: of the frames before (or 1 / this) has its depth ignored, with a warning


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
        self.submaps = SubmapManager(config.submaps, config.field, config.backend, self.device, self.gen,
                                     config.mapping.bounds_margin, config.mapping.grow_slack)
        self.stage: MappingStage | None = None          # the mapping side, made with the intrinsics
        self.refs: list[tuple[int, torch.Tensor]] = []     # per frame: (keyframe id, T_kf^-1 T)
        self.timestamps: list[float] = []
        self.failures: list[int] = []
        self.max_depth = 1.0
        self.timings = {"track": 0.0, "map": 0.0, "global_ba": 0.0}
        self.events: list[tuple[int, str, int]] = []       # (frame, what happened, submap)
        self._finished_at: int | None = None           # frame count at the last finish()
        self.mode = "threaded" if _resolve_threaded(config.mode, self.device) else "sequential"
        self.view = TrackingView()                      # threaded: what the caller's thread tracks against
        self.depth_outliers: list[int] = []            # frames whose depth was ignored (DEPTH_OUTLIER)
        self._depth_medians: list[float] = []           # median depth (m) of each frame with depth used
        self._depth_unit = 1.0                          # 1000 when the first frame's depth was millimetres
        self._in_frame = False                          # inside track(): a raise there leaves a half frame
        self.intrinsics = None
        if intrinsics is not None:
            self._setup(intrinsics)

    def _setup(self, intrinsics):
        fx, fy, cx, cy, w, h = _intrinsics_tuple(intrinsics)
        self.intrinsics = (fx, fy, cx, cy, w, h)
        self.K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float32, device=self.device)
        self.height, self.width = h, w
        c = self.cfg
        self.stage = MappingStage(c, self.K, h, w, self.device, self.gen, self.submaps, self.events, self.timings)
        self.tracker = Tracker(c.tracking, c.loss, c.render, c.field.truncation, self.K, seed=c.seed)

    @property
    def keyframes(self):
        """The global keyframe database (None before the intrinsics are known)."""
        return None if self.stage is None else self.stage.keyframes

    @property
    def mapper(self):
        return None if self.stage is None else self.stage.mapper

    @property
    def phases(self) -> dict:
        """Mapping-side phase -> [seconds, calls]."""
        return {} if self.stage is None else self.stage.phases

    @property
    def field(self) -> TriplaneField | None:
        """The active submap's field (None before the first frame)."""
        return self.submaps.field if len(self.submaps) else None

    def frame_tensors(self, rgb, depth):
        """(rgb (H, W, 3) uint8, depth (H, W) metres) of one frame, checked, on the device; depth
        in the run's unit (or, before its first frame, millimetres if the median is above 20)."""
        rgb, depth = self._checked(rgb, depth)
        valid = depth[depth > 0]
        unit = self._depth_unit if self._depth_medians else (1000.0 if valid.size and np.median(valid) > 20 else 1.0)
        return self._tensors(rgb, depth / np.float32(unit) if unit != 1.0 else depth)

    def _checked(self, rgb, depth) -> tuple[np.ndarray, np.ndarray]:
        """(rgb, depth float32, 0 where missing or not finite) as arrays; ValueError naming what is wrong."""
        rgb, depth = np.asarray(rgb), np.asarray(depth)
        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8 of shape {(self.height, self.width, 3)}, got {rgb.dtype} {rgb.shape}")
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth must have shape {(self.height, self.width)}, got {depth.shape}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth must be floating-point metres, got {depth.dtype} (divide raw sensor "
                             "values by the depth scale, e.g. 1000 or 5000)")
        return rgb, np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)

    def _tensors(self, rgb: np.ndarray, depth: np.ndarray):
        return (torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device),
                torch.from_numpy(np.ascontiguousarray(depth)).to(self.device))

    def _depth_in_metres(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth of the next frame in metres. The first frame with depth decides the unit:
        a median above 20 means millimetres (a warning; every frame is then divided by 1000). A
        later frame whose median is more than DEPTH_OUTLIER times off the running median of the
        frames before is never rescaled: a warning names it, it joins :attr:`depth_outliers`, and
        its depth is not used (the frame becomes a tracking failure: the pose is predicted)."""
        valid = depth[depth > 0]
        if not valid.size:
            return depth
        i, med = self._frames_in(), float(np.median(valid))
        if not self._depth_medians and self._depth_unit == 1.0 and med > 20.0:
            warnings.warn(f"frame {i}: median depth {med:.0f} looks like millimetres, not metres; dividing "
                          "this and every later frame by 1000", stacklevel=5)
            self._depth_unit = 1000.0
        med /= self._depth_unit
        if self._depth_medians:
            ref = float(np.median(self._depth_medians[-30:]))
            if not 1 / DEPTH_OUTLIER <= med / ref <= DEPTH_OUTLIER:
                self.depth_outliers.append(i)
                warnings.warn(f"frame {i}: median depth {med:.3g} m is {med / ref:.3g} times the running median "
                              f"{ref:.3g} m (a depth unit or scale error?); its depth is ignored", stacklevel=5)
                return np.zeros_like(depth)
        self._depth_medians.append(med)
        return depth / np.float32(self._depth_unit) if self._depth_unit != 1.0 else depth

    @property
    def resumable(self) -> bool:
        """Whether the run stands between two frames (no :meth:`track` call broke off inside a frame),
        so that a checkpoint of it continues exactly."""
        return not self._in_frame

    # ---- the per-frame loop ------------------------------------------------------------
    def track(self, rgb, depth, timestamp: float | None = None) -> np.ndarray:
        """Process one frame: rgb (H, W, 3) uint8, depth (H, W) metres (0 = missing).
        Returns the estimated pose T_wc (4, 4): after local BA in sequential mode, as tracked
        in threaded mode (mapping refines it later; see :meth:`trajectory`). If it raises,
        the run is no longer :attr:`resumable` (but for a KeyboardInterrupt in threaded mode)."""
        self._in_frame = True
        T = self._track(rgb, depth, timestamp)
        self._in_frame = False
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
                self._in_frame = False            # after its last mapped frame, and may be saved
                raise
        frame = self._new_frame(rgb, depth, timestamp)
        t0 = time.perf_counter()
        if len(self.submaps) == 0:
            frame.pose, frame.starts_map = torch.eye(4, device=self.device), True
            self.stage.start(frame.index, frame.depth, frame.pose)
            self.tracker.observe(frame.rgb, frame.depth, frame.pose)
        else:
            self._track_pose(frame, self.field, self.trajectory_tensors(last=2))
        self.timings["track"] += time.perf_counter() - t0
        return self._map_frame(frame).detach().cpu().numpy().astype(np.float64)

    def _new_frame(self, rgb, depth, timestamp) -> _Frame:
        """The next frame on the device (checked); updates the running maximum depth."""
        rgb, depth = self._checked(rgb, depth)
        rgb_u8, depth_t = self._tensors(rgb, self._depth_in_metres(depth))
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
        BA, trajectory entry. Returns the final pose T_wc (4, 4)."""
        i, event = frame.index, None
        if frame.failure is not None:             # the pose is the constant-velocity prediction
            self.failures.append(i)
            self.events.append((i, f"tracking failed: {frame.failure}", self.submaps.active))
        if not frame.starts_map:
            t0 = time.perf_counter()
            event = self.stage.update_submaps(i, frame.depth, frame.pose)
            self.timings["map"] += time.perf_counter() - t0
        T = self.stage.map(i, frame.rgb_u8, frame.rgb, frame.depth, frame.pose, event, frame.max_depth)
        return self._record(frame, T)

    def _record(self, frame: _Frame, T: torch.Tensor) -> torch.Tensor:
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

    def _frames_in(self) -> int:
        """Frames given to :meth:`track` so far (mapped or queued)."""
        with self.view.lock:
            return len(self.refs) + len(self.view.pending)

    # ---- threaded mode -------------------------------------------------------------------
    def _track_threaded(self, frame: _Frame) -> np.ndarray:
        """Track ``frame`` against the frozen field and queue it for the mapping thread."""
        if self.view.worker is None:
            self.view.start(self, self._map_queued, self.cfg.mapping_queue, self.field, self.keyframes.poses, self.refs)
        t0 = time.perf_counter()
        field, poses = self.view.snapshot(frame.index)
        self._track_pose(frame, field, poses)
        self.timings["track"] += time.perf_counter() - t0
        T = orthonormalize(frame.pose)
        self.view.queue(frame.index, frame, T)
        return T.detach().cpu().numpy().astype(np.float64)

    def _map_queued(self, frame: _Frame) -> None:
        """Mapping thread: map one queued frame, then refresh the tracker's field if the map changed."""
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            before = self._map_version()
            self._map_frame(frame)
            if frame.index % self.cfg.mapping.every == 0 or self._map_version() != before:
                with self.stage.phase("refresh"):
                    self.view.refresh(self.field)

    def _map_version(self) -> tuple:
        """Changes whenever the active field may have: training steps, submap events, growth."""
        return self.mapper.step, len(self.events), tuple(self.field.features.shape)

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
        with self.view.lock:
            if not self.refs:
                return np.zeros((0, 4, 4))
            kf = self.keyframes.poses if self.view.worker is None else self.view.kf_poses
            pending = self.view.pending
            poses = [kf[k] @ rel for k, rel in self.refs] + [pending[j] for j in sorted(pending)]
        return torch.stack(poses).cpu().numpy().astype(np.float64)

    # ---- whole sequences -----------------------------------------------------------------
    def run(self, dataset, max_frames: int | None = None, progress=None, phases=None) -> SLAMResult:
        """Run on every frame of ``dataset`` (an RGBDDataset); returns a :class:`SLAMResult`.
        ``progress(i, n, slam)`` after each frame; ``phases(name, unit)`` gives the ``progress``
        callback of :meth:`finish` and :meth:`mesh` (or None)."""
        if self.stage is None:
            self._setup(dataset.intrinsics)
        n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
        for i in range(self._frames_in(), n):
            frame = dataset[i]
            self.track(frame.rgb, frame.depth, frame.timestamp)
            if progress is not None:
                progress(i, n, self)
        phase = phases or (lambda name, unit: None)
        self.finish(phase("final global BA", "round"))
        gt = dataset.gt_poses() if dataset.has_gt else None
        return SLAMResult(np.array(self.timestamps), self.trajectory(), self.mesh(progress=phase("meshing", "pass")), {},
                          list(self.failures), None if gt is None else np.asarray(gt)[:n])

    def global_ba(self, max_depth: float | None = None) -> None:
        """One global BA call over the keyframe database (:meth:`MappingStage.global_ba`)."""
        self.stage.global_ba(self.max_depth if max_depth is None else max_depth)

    def finish(self, progress=None) -> None:
        """After the last frame (:meth:`run` calls it; a stream's caller may): every frame
        mapped, then ``mapping.final_iters`` iterations of the youngest submap and
        ``global_ba.final_rounds`` global BA calls over the whole keyframe database, which train
        the maps further and refine the keyframe poses (their time: ``timings["final_ba"]``).
        Once per frame count: called again without new frames, it does nothing.
        ``progress(done, total)`` at the start and after each step (the final mapping, then each round)."""
        g = self.cfg.global_ba
        self.flush()
        n = self._frames_in()
        if not g.enabled or g.final_rounds == 0 or self.keyframes is None or len(self.keyframes) <= 2 \
                or self._finished_at == n:
            return
        t0 = time.perf_counter()
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            steps = g.final_rounds + (self.cfg.mapping.final_iters > 0)
            if progress is not None:
                progress(0, steps)
            self.stage.final_mapping(self.max_depth)
            if steps > g.final_rounds and progress is not None:
                progress(1, steps)
            for r in range(g.final_rounds):
                self.global_ba()
                if progress is not None:
                    progress(steps - g.final_rounds + r + 1, steps)
            if self.view.worker is not None:          # threaded: tracking goes on from the refined map
                self.view.refresh(self.field)
                with self.view.lock:
                    self.view.publish(self.keyframes.poses, self.refs)
        self._finished_at = n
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
        """Everything needed to continue the run exactly, as CPU tensors, numbers, strings and
        lists/tuples/dicts of them (what ``torch.load(weights_only=True)`` reads back): this
        object's own state and that of its submap manager, keyframe database, tracker and mapper;
        ``fields=False``: without the submaps' fields (:meth:`save` writes them one by one).
        In threaded mode it first waits for the mapping thread to map the queued frames."""
        from .config import to_dict
        self.view.wait_idle()
        ready = self.stage is not None
        return {
            "config": to_dict(self.cfg), "intrinsics": self.intrinsics,
            "submaps": self.submaps.state_dict(fields),
            "keyframes": self.keyframes.state_dict() if ready else None,
            "tracker": self.tracker.state_dict() if ready else None,
            "mapper": self.mapper.state_dict(self.field) if ready and self.field is not None else None,
            "refs": [(k, rel.detach().cpu()) for k, rel in self.refs], "timestamps": list(self.timestamps),
            "failures": list(self.failures), "max_depth": self.max_depth, "timings": dict(self.timings),
            "events": list(self.events),
            "kf_since_gba": self.stage.kf_since_gba if ready else 0, "finished_at": self._finished_at,
            "depth": {"medians": list(self._depth_medians), "unit": self._depth_unit,
                      "outliers": list(self.depth_outliers)},
            "rng": {"slam": self.gen.get_state(), "torch": torch.get_rng_state()},
        }

    def load_state_dict(self, st: dict, field_of=None) -> None:
        """Restore :meth:`state_dict` into this fresh SLAM (made with the config it was saved
        with, or one of the same field sizes); ``field_of``: i -> submap i's ``{"cells", "state"}``
        when ``st`` was saved without the fields."""
        if st["intrinsics"] is None:
            return
        self._setup(st["intrinsics"])
        self.submaps.load_state_dict(st["submaps"], field_of)
        self.keyframes.load_state_dict(st["keyframes"])
        self.refs = [(k, rel.to(self.device)) for k, rel in st["refs"]]
        self.timestamps, self.failures = list(st["timestamps"]), list(st["failures"])
        self.max_depth = st["max_depth"]
        self.timings.update(st["timings"])       # in place: the mapping stage shares them
        self.events[:] = st["events"]
        self.stage.kf_since_gba, self._finished_at = st["kf_since_gba"], st["finished_at"]
        d = st["depth"]
        self._depth_medians, self._depth_unit, self.depth_outliers = list(d["medians"]), d["unit"], list(d["outliers"])
        self.gen.set_state(st["rng"]["slam"])
        torch.set_rng_state(st["rng"]["torch"])
        self.tracker.load_state_dict(st["tracker"])
        if st["mapper"] is not None:
            self.mapper.load_state_dict(st["mapper"], self.field)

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
