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
import io
import pathlib
import time
import warnings
import zipfile
from dataclasses import dataclass, field as dc_field, replace

import numpy as np
import torch

from .config import SLAMConfig, load_config
from .datasets.base import Intrinsics
from .field import TriplaneField
from .geometry import invert, orthonormalize
from .mapping import MappingStage
from .mesh import mesh_submaps
from .submaps import Submap, SubmapManager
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


def _restore_device_generator(gen: torch.Generator, state: torch.Tensor) -> None:
    """Set ``gen`` to a saved state; a state saved from another kind of device (a CUDA run loaded
    on the CPU, or back) cannot continue its stream, so ``gen`` is seeded from it instead."""
    if state.numel() == gen.get_state().numel():
        gen.set_state(state)
    else:
        gen.manual_seed(int.from_bytes(bytes(state[:8].tolist()), "little") & (2**63 - 1))


def _intrinsics_tuple(intr):
    """(fx, fy, cx, cy, width, height) from an Intrinsics or a 6-sequence."""
    if isinstance(intr, Intrinsics):
        return float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width), int(intr.height)
    vals = tuple(intr)
    if len(vals) != 6:
        raise ValueError(f"intrinsics must be an Intrinsics or (fx, fy, cx, cy, width, height), got {intr!r}")
    return (*map(float, vals[:4]), int(vals[4]), int(vals[5]))


_STATE = "state.pt"                   #: the run's state in a checkpoint; the fields are submap-NNNN.pt


def _submap_member(i: int) -> str:
    return f"submap-{i:04d}.pt"


def _read_checkpoint(path: pathlib.Path):
    """(state, field_of): the run's state of a checkpoint, and i -> submap i's {"cells", "state"},
    read when asked for. Also reads the older single-file checkpoints."""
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
        """(rgb (H, W, 3) uint8, depth (H, W) metres) of one frame, checked, on the device."""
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
        if self.stage is None:
            raise RuntimeError("SLAM.track needs intrinsics: SLAM(config, intrinsics)")
        if self.view.worker is not None:
            self.view.worker.check()
        if self.mode == "threaded" and len(self.submaps):
            try:
                return self._track_threaded(self._new_frame(rgb, depth, timestamp))
            except KeyboardInterrupt:
                self.view.stop()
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
        rgb_u8, depth_t = self.frame_tensors(rgb, depth)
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
    def run(self, dataset, max_frames: int | None = None, progress=None) -> SLAMResult:
        """Run on every frame of ``dataset`` (an RGBDDataset); returns a :class:`SLAMResult`."""
        if self.stage is None:
            self._setup(dataset.intrinsics)
        n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
        for i in range(self._frames_in(), n):
            frame = dataset[i]
            self.track(frame.rgb, frame.depth, frame.timestamp)
            if progress is not None:
                progress(i, n, self)
        self.finish()
        gt = dataset.gt_poses() if dataset.has_gt else None
        return SLAMResult(np.array(self.timestamps), self.trajectory(), self.mesh(), {},
                          list(self.failures), None if gt is None else np.asarray(gt)[:n])

    def global_ba(self, max_depth: float | None = None) -> None:
        """One global BA call over the keyframe database (:meth:`MappingStage.global_ba`)."""
        self.stage.global_ba(self.max_depth if max_depth is None else max_depth)

    def finish(self) -> None:
        """After the last frame (:meth:`run` calls it; a stream's caller may): every frame
        mapped, then ``mapping.final_iters`` iterations of the youngest submap and
        ``global_ba.final_rounds`` global BA calls over the whole keyframe database, which train
        the maps further and refine the keyframe poses (their time: ``timings["final_ba"]``).
        Once per frame count: called again without new frames, it does nothing."""
        g = self.cfg.global_ba
        self.flush()
        n = self._frames_in()
        if not g.enabled or g.final_rounds == 0 or self.keyframes is None or len(self.keyframes) <= 2 \
                or self._finished_at == n:
            return
        t0 = time.perf_counter()
        with torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext():
            self.stage.final_mapping(self.max_depth)
            for _ in range(g.final_rounds):
                self.global_ba()
            if self.view.worker is not None:          # threaded: tracking goes on from the refined map
                self.view.refresh(self.field)
                with self.view.lock:
                    self.view.publish(self.keyframes.poses, self.refs)
        self._finished_at = n
        self.timings["final_ba"] = self.timings.get("final_ba", 0.0) + time.perf_counter() - t0

    def mesh(self, voxel: float | None = None, submap: int | None = None):
        """Mesh (trimesh) of all submaps fused by IDW (or of one ``submap``), limited to space seen
        by a keyframe and observed by a submap (an untrained field's zero level set is no surface)."""
        import trimesh
        self.flush()
        if self.field is None:
            return trimesh.Trimesh()
        ids = list(range(len(self.submaps))) if submap is None else [submap]
        return mesh_submaps(self.submaps, self.keyframes, self.cfg, ids, voxel or self.cfg.mesh.voxel)

    # ---- checkpoints -----------------------------------------------------------------------
    def state_dict(self, fields: bool = True) -> dict:
        """Everything needed to continue the run exactly (CPU tensors, numpy, plain Python);
        ``fields=False``: without the submaps' fields (:meth:`save` writes them one by one).
        In threaded mode it first waits for the mapping thread to map the queued frames."""
        from .config import to_dict
        self.view.wait_idle()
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
            "events": list(self.events), "sift": self.keyframes.sift if self.keyframes is not None else {},
            "matches": self.keyframes.matches if self.keyframes is not None else {},
            "kf_since_gba": self.stage.kf_since_gba if self.keyframes is not None else 0,
            "finished_at": self._finished_at,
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
        slam.max_depth = st["max_depth"]
        slam.timings.update(st["timings"])       # in place: the mapping stage shares them
        slam.events[:] = st["events"]
        kfs.sift, kfs.matches, slam.stage.kf_since_gba = st["sift"], st["matches"], st["kf_since_gba"]
        slam._finished_at = st.get("finished_at")
        slam.gen.set_state(st["rng"]["slam"])
        torch.set_rng_state(st["rng"]["torch"])
        slam.tracker.gen.set_state(st["rng"]["tracker"])
        slam.mapper.gen.set_state(st["rng"]["mapper"])
        if st["rng"].get("mapper_rays") is not None:
            _restore_device_generator(slam.mapper.dgen, st["rng"]["mapper_rays"])
        slam.tracker.step, slam.mapper.step = st["steps"]
        for scale, sd in st["optim"]:
            slam.mapper.optimizer_for(slam.field, scale).load_state_dict(sd)
        return slam
