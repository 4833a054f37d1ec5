"""Core dataset types: Intrinsics, Frame, DatasetError and the lazy RGBDDataset base.

Conventions: poses are camera-to-world 4x4 ``T_wc`` (float64), OpenCV camera axes
(x right, y down, z forward); depth is float32 metres with 0 = invalid; colour is uint8 RGB.
Pixel centres sit at integer coordinates (so a centred principal point is ``(W-1)/2``).
"""
from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["DatasetError", "Intrinsics", "Frame", "RGBDDataset", "FileRGBDDataset",
           "read_rgb", "read_depth", "quat_to_rot", "rot_to_quat", "slerp"]


class DatasetError(ValueError):
    """A dataset folder or file is missing, unreadable or inconsistent (message names the file)."""


# ----------------------------------------------------------------------------- intrinsics
@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a ``width`` x ``height`` image (pixels, no distortion)."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or v <= 0:
                raise ValueError(f"Intrinsics.{name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"Intrinsics.{name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Intrinsics.{name} must be positive, got {getattr(self, name)}")
        if not -0.5 <= self.cx <= self.width - 0.5:
            raise ValueError(f"Intrinsics.cx={self.cx} is outside the image (width {self.width})")
        if not -0.5 <= self.cy <= self.height - 0.5:
            raise ValueError(f"Intrinsics.cy={self.cy} is outside the image (height {self.height})")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    @classmethod
    def from_K(cls, K, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)

    def scaled(self, factor_or_size) -> "Intrinsics":
        """Intrinsics of the image resized by a factor or to ``(w, h)`` (pixel-centre exact, as cv2.resize)."""
        w, h = resize_target(self.size, factor_or_size)
        sx, sy = w / self.width, h / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, w, h)

    def cropped(self, edge: int) -> "Intrinsics":
        """Intrinsics after cutting ``edge`` pixels from every border."""
        e = int(edge)
        if e < 0 or 2 * e >= min(self.width, self.height):
            raise ValueError(f"crop_edge={edge} does not fit a {self.width}x{self.height} image")
        return Intrinsics(self.fx, self.fy, self.cx - e, self.cy - e, self.width - 2 * e, self.height - 2 * e)


def resize_target(size, factor_or_size) -> tuple[int, int]:
    """(w, h) after resizing an image of ``size=(w, h)`` by a factor or to an explicit ``(w, h)``."""
    if np.isscalar(factor_or_size):
        f = float(factor_or_size)
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"resize factor must be positive and finite, got {factor_or_size!r}")
        w, h = round(size[0] * f), round(size[1] * f)
    else:
        w, h = (int(v) for v in factor_or_size)
    if w <= 0 or h <= 0:
        raise ValueError(f"resize target {factor_or_size!r} gives an empty image")
    return w, h


# ----------------------------------------------------------------------------- frames
@dataclass
class Frame:
    """One RGB-D frame: rgb (H, W, 3) uint8 RGB, depth (H, W) float32 metres (0 = invalid),
    pose (4, 4) float64 camera-to-world T_wc or None."""
    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray | None = None


# ----------------------------------------------------------------------------- image io
def read_rgb(path) -> np.ndarray:
    """Read a colour image as (H, W, 3) uint8 RGB; DatasetError if missing or undecodable."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: colour image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot decode colour image (corrupt or unsupported format)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path, scale: float, invalid: tuple[int, ...] = ()) -> np.ndarray:
    """Read a uint16 depth PNG (or a .npy of metres) as (H, W) float32 metres, 0 = invalid."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: depth image not found")
    if path.suffix == ".npy":
        try:
            raw = np.load(path)
        except Exception as e:  # noqa: BLE001 - any decoding failure is a bad file
            raise DatasetError(f"{path}: cannot read depth array ({e})") from e
        if raw.ndim != 2:
            raise DatasetError(f"{path}: depth array has shape {raw.shape}, expected (H, W)")
        depth = raw.astype(np.float32) / (scale if raw.dtype.kind in "iu" else 1.0)
        return sanitize_depth(depth)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: cannot decode depth image (corrupt or unsupported format)")
    if raw.ndim != 2:
        raise DatasetError(f"{path}: depth image has {raw.shape[2]} channels, expected one (uint16)")
    if raw.dtype != np.uint16:
        raise DatasetError(f"{path}: depth image is {raw.dtype}, expected uint16")
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    return depth


def sanitize_depth(depth: np.ndarray) -> np.ndarray:
    """float32 copy with NaN, inf and negative values set to 0."""
    depth = np.asarray(depth, dtype=np.float32).copy()
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


# ----------------------------------------------------------------------------- rotations
def quat_to_rot(q) -> np.ndarray:
    """Quaternions (..., 4) as (qx, qy, qz, qw), normalised -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rot_to_quat(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) (qx, qy, qz, qw), qw >= 0
    (a slightly non-orthogonal matrix gives its nearest rotation's quaternion)."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = q * np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def slerp(q0, q1, w) -> np.ndarray:
    """Spherical interpolation between quaternions q0 and q1 (..., 4), pairwise, with weights
    w (...,) in [0, 1] (the shorter arc)."""
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    shape = np.broadcast_shapes(q0.shape[:-1], q1.shape[:-1], np.shape(w))
    a = Rotation.from_quat(np.broadcast_to(q0, shape + (4,)).reshape(-1, 4))
    b = Rotation.from_quat(np.broadcast_to(q1, shape + (4,)).reshape(-1, 4))
    w = np.broadcast_to(np.asarray(w, float), shape).reshape(-1)
    q = (a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * w[:, None])).as_quat()   # a (a^-1 b)^w
    return q.reshape(shape + (4,))


def pose_from_tq(t, q) -> np.ndarray:
    """Translations (N, 3) and quaternions (N, 4) xyzw -> T_wc (N, 4, 4)."""
    t = np.asarray(t, float)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = quat_to_rot(q)
    T[:, :3, 3] = t
    return T


# ----------------------------------------------------------------------------- datasets
@dataclass
class _Options:
    stride: int = 1
    start: int = 0
    end: int | None = None
    resize: object = None
    crop_edge: int = 0
    max_depth: float | None = None
    on_bad_frame: str = "raise"

    def __post_init__(self):
        if int(self.stride) < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if int(self.crop_edge) < 0:
            raise ValueError(f"crop_edge must be >= 0, got {self.crop_edge}")
        if self.max_depth is not None and not self.max_depth > 0:
            raise ValueError(f"max_depth must be positive, got {self.max_depth}")
        if self.on_bad_frame not in ("raise", "skip"):
            raise ValueError(f"on_bad_frame must be 'raise' or 'skip', got {self.on_bad_frame!r}")


class RGBDDataset:
    """Lazy RGB-D sequence: frames are read and preprocessed on ``__getitem__``.

    Options (every loader): ``stride``, ``start``/``end`` (python slice of the raw frame list,
    applied before the stride), ``resize`` (factor or ``(w, h)``; colour area/linear, depth
    nearest), ``crop_edge`` (pixels cut from each border after resizing), ``max_depth``
    (metres; deeper -> 0), ``on_bad_frame`` ('raise' or 'skip': a frame that cannot be read is
    replaced by the next readable one (or the previous one at the end), a warning is issued and
    its dataset index is appended to ``bad_frames``; ``index`` of the returned Frame stays the
    requested one, ``timestamp`` and ``pose`` are those of the frame actually read).

    Subclasses call ``_setup(timestamps, poses, intrinsics)`` and implement ``_read(k)`` for raw
    record ``k`` returning ``(rgb, depth_m, label)``.
    """
    name: str = "rgbd"
    depth_scale: float = 1.0

    def __init__(self, *, stride=1, start=0, end=None, resize=None, crop_edge=0,
                 max_depth=None, on_bad_frame="raise"):
        self.options = _Options(int(stride), start, end, resize, int(crop_edge), max_depth, on_bad_frame)
        self.bad_frames: list[int] = []
        self._scale_warned = False

    # -- set-up by subclasses
    def _setup(self, timestamps, poses, intrinsics: Intrinsics):
        o = self.options
        n = len(timestamps)
        if n == 0:
            raise DatasetError(f"{getattr(self, 'root', self.name)}: no frames found")
        self._sel = np.arange(n)[o.start:o.end:o.stride]
        if len(self._sel) == 0:
            raise DatasetError(f"{getattr(self, 'root', self.name)}: start={o.start}, end={o.end} "
                               f"selects no frame of {n}")
        self._all_timestamps = np.asarray(timestamps, dtype=np.float64)
        self._poses = None if poses is None else np.asarray(poses, dtype=np.float64)
        self.native_intrinsics = intrinsics
        K = intrinsics if o.resize is None else intrinsics.scaled(o.resize)
        self.intrinsics = K.cropped(o.crop_edge) if o.crop_edge else K

    def _read(self, k: int):
        raise NotImplementedError

    # -- public API
    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 seconds of the selected frames."""
        return self._all_timestamps[self._sel]

    @property
    def has_gt(self) -> bool:
        return self._poses is not None and bool(np.isfinite(self._poses[self._sel]).all(axis=(1, 2)).any())

    def gt_poses(self) -> np.ndarray | None:
        """(N, 4, 4) float64 T_wc of the selected frames (NaN where a frame has none) or None."""
        return None if self._poses is None else self._poses[self._sel].copy()

    def __len__(self) -> int:
        return len(self._sel)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i) -> Frame:
        n = len(self)
        i = int(i)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        i %= n
        for j in list(range(i, n)) + list(range(i - 1, -1, -1)):
            try:
                return self._frame(i, int(self._sel[j]))
            except DatasetError as e:
                if self.options.on_bad_frame == "raise":
                    raise
                if j not in self.bad_frames:
                    self.bad_frames.append(j)
                    warnings.warn(f"skipping bad frame {j}: {e}", stacklevel=2)
        raise DatasetError(f"{getattr(self, 'root', self.name)}: no readable frame at all")

    def __repr__(self) -> str:
        K = self.intrinsics
        return (f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, "
                f"size={K.width}x{K.height}, has_gt={self.has_gt})")

    # -- per-frame pipeline
    def _frame(self, i: int, k: int) -> Frame:
        rgb, depth, label = self._read(k)
        self._check_sizes(rgb, depth, label)
        depth = sanitize_depth(depth)
        self._check_scale(depth, label)
        rgb, depth = self._preprocess(rgb, depth)
        pose = None
        if self._poses is not None and np.isfinite(self._poses[k]).all():
            pose = self._poses[k].copy()
        return Frame(i, float(self._all_timestamps[k]), rgb, depth, pose)

    def _check_sizes(self, rgb, depth, label):
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(f"{label}: colour is {rgb.shape[1]}x{rgb.shape[0]} but depth is "
                               f"{depth.shape[1]}x{depth.shape[0]}")
        K = self.native_intrinsics
        if depth.shape != (K.height, K.width):
            raise DatasetError(f"{label}: image is {depth.shape[1]}x{depth.shape[0]} but the "
                               f"intrinsics are for {K.width}x{K.height}")

    def _check_scale(self, depth, label):
        if self._scale_warned:
            return
        valid = depth[depth > 0]
        if valid.size and float(np.median(valid)) > 20.0:
            self._scale_warned = True
            warnings.warn(f"{label}: median depth {np.median(valid):.1f} m > 20 m; the depth looks "
                          f"like millimetres — check depth_scale (now {self.depth_scale})", stacklevel=3)

    def _preprocess(self, rgb, depth):
        o = self.options
        if o.max_depth is not None:
            depth[depth > o.max_depth] = 0.0
        if o.resize is not None:
            w, h = self.native_intrinsics.scaled(o.resize).size
            if (w, h) != (depth.shape[1], depth.shape[0]):
                shrink = w * h < depth.size
                rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
                depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        e = o.crop_edge
        if e:
            rgb, depth = rgb[e:-e, e:-e], depth[e:-e, e:-e]
        return np.ascontiguousarray(rgb), np.ascontiguousarray(depth, dtype=np.float32)


class FileRGBDDataset(RGBDDataset):
    """RGBDDataset whose frames are (colour file, depth file) pairs on disk."""

    def __init__(self, root, **options):
        super().__init__(**options)
        self.root = Path(root)
        self.name = self.root.name
        self.rgb_paths: list[Path] = []
        self.depth_paths: list[Path] = []

    def _read(self, k: int):
        rgb = read_rgb(self.rgb_paths[k])
        depth = self._read_depth(self.depth_paths[k])
        return rgb, depth, f"{self.rgb_paths[k]} / {self.depth_paths[k].name}"

    def _read_depth(self, path):
        return read_depth(path, self.depth_scale)


def parse_intrinsics(value, width=None, height=None) -> Intrinsics | None:
    """Intrinsics from an Intrinsics, a (fx, fy, cx, cy[, w, h]) sequence, or None."""
    if value is None or isinstance(value, Intrinsics):
        return value
    v = [float(x) for x in value]
    if len(v) == 6:
        return Intrinsics(*v[:4], int(v[4]), int(v[5]))
    if len(v) == 4 and width and height:
        return Intrinsics(*v, width, height)
    raise ValueError(f"intrinsics must be Intrinsics or (fx, fy, cx, cy[, width, height]), got {value!r}")


def load_matrix(path, shape=(4, 4)) -> np.ndarray:
    """Read a whitespace-separated matrix file; DatasetError naming the file on failure."""
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: cannot parse matrix ({e})") from e
    if m.size != int(np.prod(shape)):
        raise DatasetError(f"{path}: expected {shape[0]}x{shape[1]} numbers, found {m.size}")
    return m.reshape(shape)


def sorted_files(folder: Path, patterns, key=None) -> list[Path]:
    """Files in ``folder`` matching any glob pattern, sorted by ``key`` (default: name)."""
    out = {p for pat in patterns for p in folder.glob(pat) if p.is_file()}
    return sorted(out, key=key or (lambda p: p.name))


def numeric_key(p: Path):
    """Sort key by the number(s) in a file stem (``frame12`` < ``frame100``)."""
    nums = re.findall(r"\d+(?:\.\d+)?", p.stem)
    return (float(nums[-1]) if nums else math.inf, p.name)


def image_size(path) -> tuple[int, int]:
    """(w, h) of an image file (reads it once)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image (corrupt or unsupported format)")
    return img.shape[1], img.shape[0]

