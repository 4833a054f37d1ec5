"""plgslam.SLAM: the system a user calls.

    slam = plgslam.SLAM(config)                 # or SLAM(config, intrinsics) for streaming
    result = slam.run(dataset)                  # trajectory, mesh, metrics
    pose = slam.track(rgb, depth, timestamp)    # one frame at a time
"""
from __future__ import annotations

import pathlib
import time
from dataclasses import dataclass, field as dc_field

import numpy as np
import torch

from .config import SLAMConfig, load_config
from .field import TriplaneField
from .geometry import invert
from .keyframes import KeyframeDatabase, backproject
from .mapper import Mapper
from .mesh import extract_mesh, seen_mask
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


def _intrinsics_tuple(intr):
    """(fx, fy, cx, cy, width, height) from an Intrinsics or a 6-sequence."""
    if hasattr(intr, "fx"):
        return float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), int(intr.width), int(intr.height)
    vals = tuple(intr)
    if len(vals) != 6:
        raise ValueError(f"intrinsics must be an Intrinsics or (fx, fy, cx, cy, width, height), got {intr!r}")
    return (*map(float, vals[:4]), int(vals[4]), int(vals[5]))


class SLAM:
    """Neural RGB-D SLAM (PLGSLAM).

    Args:
        config: :class:`SLAMConfig`, a YAML path, or None for the defaults.
        intrinsics: needed for :meth:`track`; :meth:`run` takes them from the dataset.
        overrides: ``["mapping.iters=20", ...]`` applied on top of ``config``.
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
        self.field: TriplaneField | None = None
        self.keyframes: KeyframeDatabase | None = None
        self.refs: list[tuple[int, torch.Tensor]] = []     # per frame: (keyframe id, T_kf^-1 T)
        self.timestamps: list[float] = []
        self.failures: list[int] = []
        self.max_depth = 1.0
        self.timings = {"track": 0.0, "map": 0.0}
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
        self.mapper = Mapper(c.mapping, c.loss, c.render, tr, self.keyframes, seed=c.seed)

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
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        return (torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device),
                torch.from_numpy(depth).to(self.device))

    # ---- the per-frame loop ------------------------------------------------------------
    def track(self, rgb, depth, timestamp: float | None = None) -> np.ndarray:
        """Process one frame: rgb (H, W, 3) uint8, depth (H, W) metres (0 = missing).
        Returns the estimated pose T_wc (4, 4)."""
        if self.keyframes is None:
            raise RuntimeError("SLAM.track needs intrinsics: SLAM(config, intrinsics)")
        rgb_u8, depth_t = self._check_frame(rgb, depth)
        rgb_f = rgb_u8.float() / 255.0
        i = len(self.refs)
        valid = depth_t[depth_t > 0]
        if valid.numel():
            self.max_depth = max(self.max_depth, float(valid.max()) * 1.1)
        t0 = time.perf_counter()
        if self.field is None:
            T = torch.eye(4, device=self.device)
            bounds = self._bounds_of(depth_t, T)
            if bounds is None:
                raise ValueError(f"frame {i}: the first frame has no valid depth; cannot start the map")
            self.field = TriplaneField(*[b.cpu() for b in bounds], self.cfg.field, self.cfg.backend,
                                       generator=self.gen).to(self.device)
        else:
            T_init = predict_pose(self.trajectory_tensors(), self.cfg.tracking.const_velocity)
            res = self.tracker.track(self.field, rgb_f, depth_t, T_init, self.max_depth)
            T = res.pose
            if res.failed:
                self.failures.append(i)
            bounds = self._bounds_of(depth_t, T)
            if bounds is not None and self.field.grow(*[b.cpu() for b in bounds]):
                self.field.to(self.device)
        t1 = time.perf_counter()
        self.timings["track"] += t1 - t0
        mc = self.cfg.mapping
        kf_id = -1
        if i % mc.keyframe_every == 0:
            kf_id = self.keyframes.add(i, rgb_u8, depth_t, T)
        if i % mc.every == 0:
            window = self.mapper.select_window(depth_t, T, list(range(len(self.keyframes))))
            if kf_id >= 0:                      # the current frame is in the window already
                window = [k for k in window if k != kf_id]
            iters = mc.first_iters if i == 0 else mc.iters
            T = self.mapper.run(self.field, rgb_f, depth_t, T, iters, window, self.max_depth,
                                optimize_poses=i > 0 and mc.optimize_poses)
            if kf_id >= 0:
                self.keyframes.poses[kf_id] = T
        self.timings["map"] += time.perf_counter() - t1
        ref = kf_id if kf_id >= 0 else len(self.keyframes) - 1
        self.refs.append((ref, invert(self.keyframes.poses[ref]) @ T))
        self.timestamps.append(float(i if timestamp is None else timestamp))
        return T.detach().cpu().numpy().astype(np.float64)

    def trajectory_tensors(self) -> list[torch.Tensor]:
        """Current pose of every frame: its keyframe's (possibly refined) pose times the
        relative pose it was tracked with."""
        return [self.keyframes.poses[k] @ rel for k, rel in self.refs]

    def trajectory(self) -> np.ndarray:
        """(N, 4, 4) estimated T_wc of every frame so far."""
        if not self.refs:
            return np.zeros((0, 4, 4))
        return torch.stack(self.trajectory_tensors()).cpu().numpy().astype(np.float64)

    # ---- whole sequences -----------------------------------------------------------------
    def run(self, dataset, max_frames: int | None = None, progress=None) -> SLAMResult:
        """Run on every frame of ``dataset`` (an RGBDDataset); returns a :class:`SLAMResult`."""
        if self.keyframes is None:
            self._setup(dataset.intrinsics)
        n = len(dataset) if max_frames is None else min(max_frames, len(dataset))
        for i in range(len(self.refs), n):
            frame = dataset[i]
            self.track(frame.rgb, frame.depth, frame.timestamp)
            if progress is not None:
                progress(i, n, self)
        gt = dataset.gt_poses() if getattr(dataset, "has_gt", False) else None
        return SLAMResult(np.array(self.timestamps), self.trajectory(), self.mesh(), {},
                          list(self.failures), None if gt is None else np.asarray(gt)[:n])

    # ---- outputs -------------------------------------------------------------------------
    def mesh(self, voxel: float | None = None):
        """Mesh (trimesh) of the map, limited to space seen by a keyframe."""
        import trimesh
        if self.field is None:
            return trimesh.Trimesh()
        f, tr = self.field, self.cfg.field.truncation
        mask_fn = (lambda p: seen_mask(p, self.keyframes, tr)) if self.cfg.mesh.visibility else None
        return extract_mesh(f.sdf, lambda p: f(p)[1], f.lo, f.hi, voxel or self.cfg.mesh.voxel, mask_fn)
