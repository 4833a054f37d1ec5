"""TUM RGB-D benchmark layout (rgb.txt, depth.txt, groundtruth.txt, optional associations.txt).

Depth PNGs are uint16 with 5000 = 1 m. Ground truth lines are ``t tx ty tz qx qy qz qw``
(camera-to-world, OpenCV axes). Frames are colour images that have a depth image within
``max_time_diff`` seconds; their pose is the nearest ground-truth sample within that tolerance
(``pose_interp='nearest'``) or interpolated between the bracketing samples (``'linear'``:
lerp + slerp, both neighbours within ``max_time_diff``); frames without one get NaN / None.
Intrinsics come from the sequence name (freiburg1/2/3, ``fr1``..``fr3``) unless overridden.
freiburg1/2 images are distorted; this loader does not undistort them.
"""
from __future__ import annotations

import re
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from .base import DatasetError, FileRGBDDataset, Intrinsics, parse_intrinsics, pose_from_tq, rot_to_quat, slerp

__all__ = ["TUMDataset", "TUM_INTRINSICS", "read_tum_list", "associate"]

TUM_INTRINSICS = {  # fx, fy, cx, cy of the 640x480 images (TUM RGB-D "calibrated" values)
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


def read_tum_list(path: Path, min_cols: int, files: tuple[int, ...] = ()) -> list[list[str]]:
    """Rows of a TUM text file (comments and blank lines dropped); DatasetError naming the line if
    malformed. With ``files`` (the columns holding file names): the timestamps of column 0 must be
    numbers that increase down the file, and each file name must be a relative path inside the
    dataset folder (no absolute path, no '..')."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    rows, last = [], [None]
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.replace(",", " ").split()
        if len(cols) < min_cols:
            raise DatasetError(f"{path}:{n}: expected {min_cols} columns, got {len(cols)}")
        if files:
            _check_row(path, n, cols[0], [cols[c] for c in files], last)
        rows.append(cols)
    return rows


def _check_row(path: Path, n: int, stamp: str, names: list[str], last: list) -> None:
    """A list line's timestamp (after ``last[0]``, then stored there) and file names (confined)."""
    try:
        t = float(stamp)
    except ValueError:
        raise DatasetError(f"{path}:{n}: timestamp {stamp!r} is not a number") from None
    if last[0] is not None and not t > last[0]:
        raise DatasetError(f"{path}:{n}: timestamp {stamp} is not after the line before ({last[0]!r}); the "
                           "list must be in time order (sort it by its first column)")
    last[0] = t
    for name in names:
        p = PurePosixPath(name.replace("\\", "/"))
        if p.is_absolute() or ".." in p.parts or PureWindowsPath(name).drive:
            raise DatasetError(f"{path}:{n}: {name} is outside the dataset folder (file names must be "
                               "relative paths inside it)")


def associate(t_a: np.ndarray, t_b: np.ndarray, max_diff: float) -> list[tuple[int, int]]:
    """Greedy one-to-one nearest-timestamp matching (as TUM's associate.py), sorted by t_a."""
    if len(t_a) == 0 or len(t_b) == 0:
        return []
    diff = np.abs(t_a[:, None] - t_b[None, :]) if len(t_a) * len(t_b) < 4e7 else None
    pairs = []
    if diff is not None:
        ia, ib = np.nonzero(diff <= max_diff)
        order = np.argsort(diff[ia, ib], kind="stable")
        pairs = list(zip(ia[order], ib[order]))
    else:  # long sequences: candidates from the 2 nearest neighbours only
        j = np.clip(np.searchsorted(t_b, t_a), 1, len(t_b) - 1)
        for a, jj in enumerate(j):
            for b in (jj - 1, jj):
                if abs(t_a[a] - t_b[b]) <= max_diff:
                    pairs.append((a, b))
        pairs.sort(key=lambda ab: abs(t_a[ab[0]] - t_b[ab[1]]))
    used_a, used_b, out = set(), set(), []
    for a, b in pairs:
        if a not in used_a and b not in used_b:
            used_a.add(a)
            used_b.add(b)
            out.append((int(a), int(b)))
    return sorted(out)


def sequence_intrinsics(root: Path, header: str = "") -> tuple[float, float, float, float]:
    """TUM intrinsics guessed from the folder name or the rgb.txt header."""
    m = re.search(r"(?:freiburg|fr)([123])", f"{root.name} {root.parent.name} {header}".lower())
    return TUM_INTRINSICS[f"freiburg{m.group(1)}"] if m else TUM_INTRINSICS["default"]


class TUMDataset(FileRGBDDataset):
    """TUM RGB-D sequence folder. See the module docstring for association and pose rules."""
    depth_scale = 5000.0

    def __init__(self, root, *, intrinsics=None, depth_scale=5000.0, max_time_diff=0.02,
                 pose_interp="nearest", use_associations=True, **options):
        super().__init__(root, **options)
        if pose_interp not in ("nearest", "linear"):
            raise ValueError(f"pose_interp must be 'nearest' or 'linear', got {pose_interp!r}")
        self.depth_scale = float(depth_scale)
        self.max_time_diff = float(max_time_diff)
        t_rgb, rgb, t_d, dep = self._pairs(use_associations)
        self.rgb_paths = [self.root / p for p in rgb]
        self.depth_paths = [self.root / p for p in dep]
        poses = self._gt(t_rgb, pose_interp)
        header = (self.root / "rgb.txt").read_text()[:400] if (self.root / "rgb.txt").is_file() else ""
        K = parse_intrinsics(intrinsics, 640, 480) or Intrinsics(*sequence_intrinsics(self.root, header), 640, 480)
        self._setup(t_rgb, poses, K)

    def _pairs(self, use_associations):
        assoc = self.root / "associations.txt"
        if use_associations and assoc.is_file():
            rows = read_tum_list(assoc, 4, files=(1, 3))
            if rows and "depth" in rows[0][1] and "rgb" in rows[0][3]:  # depth-first file
                rows = [[r[2], r[3], r[0], r[1]] for r in rows]
            return (np.array([float(r[0]) for r in rows]), [r[1] for r in rows],
                    np.array([float(r[2]) for r in rows]), [r[3] for r in rows])
        rgb = read_tum_list(self.root / "rgb.txt", 2, files=(1,))
        dep = read_tum_list(self.root / "depth.txt", 2, files=(1,))
        t_rgb = np.array([float(r[0]) for r in rgb])
        t_dep = np.array([float(r[0]) for r in dep])
        pairs = associate(t_rgb, t_dep, self.max_time_diff)
        if not pairs:
            raise DatasetError(f"{self.root}: no colour/depth pair within {self.max_time_diff} s")
        a, b = (np.array(x) for x in zip(*pairs))
        return t_rgb[a], [rgb[i][1] for i in a], t_dep[b], [dep[i][1] for i in b]

    def _gt(self, t: np.ndarray, interp: str) -> np.ndarray | None:
        path = self.root / "groundtruth.txt"
        if not path.is_file():
            return None
        rows = read_tum_list(path, 8)
        if not rows:
            return None
        gt = np.array([[float(v) for v in r[:8]] for r in rows])
        gt = gt[np.argsort(gt[:, 0], kind="stable")]
        tg, T = gt[:, 0], pose_from_tq(gt[:, 1:4], gt[:, 4:8])
        out = np.full((len(t), 4, 4), np.nan)
        j = np.clip(np.searchsorted(tg, t), 1, max(len(tg) - 1, 1))
        lo, hi = np.maximum(j - 1, 0), np.minimum(j, len(tg) - 1)
        if interp == "nearest":
            near = np.where(np.abs(tg[lo] - t) <= np.abs(tg[hi] - t), lo, hi)
            ok = np.abs(tg[near] - t) <= self.max_time_diff
            out[ok] = T[near[ok]]
            return out
        span = tg[hi] - tg[lo]
        w = np.clip(np.where(span > 0, (t - tg[lo]) / np.where(span > 0, span, 1), 0.0), 0, 1)
        ok = (np.abs(t - tg[lo]) <= self.max_time_diff) & (np.abs(tg[hi] - t) <= self.max_time_diff)
        q = slerp(rot_to_quat(T[lo, :3, :3]), rot_to_quat(T[hi, :3, :3]), w)
        p = (1 - w)[:, None] * T[lo, :3, 3] + w[:, None] * T[hi, :3, 3]
        out[ok] = pose_from_tq(p, q)[ok]
        return out
