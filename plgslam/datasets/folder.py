"""A generic folder: ``rgb/`` (or ``color/``) + ``depth/`` + an intrinsics file, optional poses.

- colour and depth files pair by sorted order (numbers in the names sort numerically);
  depth is uint16 PNG divided by ``depth_scale`` (default 1000) or ``.npy`` (float = metres);
- ``intrinsics.txt``: ``fx fy cx cy [depth_scale]`` on one line, or a 3x3 matrix (9 numbers);
  ``intrinsics.json`` / ``.yaml`` / ``.yml``: keys fx, fy, cx, cy, optional width, height,
  depth_scale. The image size is read from the first depth image when not given;
- poses (optional): ``poses.txt`` (one row-major 4x4 T_wc per line, or 4 lines per pose) or
  ``poses/`` with one 4x4 text file per frame, named like the colour files;
- timestamps: the file stems when all are decimal numbers (``1341841873.4.png``), else index / 30.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .base import DatasetError, FileRGBDDataset, Intrinsics, image_size, load_matrix, numeric_key, sorted_files

__all__ = ["FolderDataset", "find_intrinsics_file", "read_intrinsics_file"]

INTRINSICS_NAMES = ("intrinsics.txt", "intrinsics.json", "intrinsics.yaml", "intrinsics.yml")


def find_intrinsics_file(root: Path) -> Path | None:
    return next((root / n for n in INTRINSICS_NAMES if (root / n).is_file()), None)


def read_intrinsics_file(path: Path) -> dict:
    """dict with fx, fy, cx, cy and optionally width, height, depth_scale."""
    try:
        if path.suffix == ".txt":
            v = [float(x) for x in path.read_text().replace(",", " ").split()]
            if len(v) == 9:
                return dict(fx=v[0], fy=v[4], cx=v[2], cy=v[5])
            if len(v) not in (4, 5):
                raise ValueError(f"expected 'fx fy cx cy [depth_scale]' or 9 numbers, got {len(v)} numbers")
            d = dict(zip(("fx", "fy", "cx", "cy", "depth_scale"), v))
        else:
            if path.suffix == ".json":
                d = json.loads(path.read_text())
            else:
                import yaml
                d = yaml.safe_load(path.read_text())
            if not isinstance(d, dict) or not {"fx", "fy", "cx", "cy"} <= set(d):
                raise ValueError("needs keys fx, fy, cx, cy")
        return d
    except Exception as e:  # noqa: BLE001 - any parse failure names the file
        raise DatasetError(f"{path}: bad intrinsics file ({e})") from e


class FolderDataset(FileRGBDDataset):
    """Generic RGB-D folder (see the module docstring)."""

    def __init__(self, root, *, intrinsics=None, depth_scale=None, **options):
        super().__init__(root, **options)
        rgb_dir = next((self.root / n for n in ("rgb", "color", "image") if (self.root / n).is_dir()), None)
        if rgb_dir is None or not (self.root / "depth").is_dir():
            raise DatasetError(f"{self.root}: expected rgb/ (or color/) and depth/ folders")
        self.rgb_paths = sorted_files(rgb_dir, ["*.jpg", "*.jpeg", "*.png"], numeric_key)
        self.depth_paths = sorted_files(self.root / "depth", ["*.png", "*.npy"], numeric_key)
        if len(self.rgb_paths) != len(self.depth_paths):
            raise DatasetError(f"{self.root}: {len(self.rgb_paths)} colour but {len(self.depth_paths)} depth files")
        if not self.rgb_paths:
            raise DatasetError(f"{self.root}: no images in {rgb_dir.name}/ and depth/")
        K, scale = self._intrinsics(intrinsics)
        self.depth_scale = float(depth_scale or scale or 1000.0)
        self._setup(self._timestamps(), self._poses_from(), K)

    def _intrinsics(self, intrinsics):
        if isinstance(intrinsics, Intrinsics):
            return intrinsics, None
        path = Path(intrinsics) if isinstance(intrinsics, (str, Path)) else find_intrinsics_file(self.root)
        if intrinsics is not None and not isinstance(intrinsics, (str, Path)):
            d = dict(zip(("fx", "fy", "cx", "cy", "width", "height"), intrinsics))
        elif path is None:
            raise DatasetError(f"{self.root}: no intrinsics file ({', '.join(INTRINSICS_NAMES)})")
        else:
            d = read_intrinsics_file(path)
        if "width" not in d or "height" not in d:
            d["width"], d["height"] = image_size(self.depth_paths[0]) if self.depth_paths[0].suffix == ".png" \
                else np.load(self.depth_paths[0]).shape[::-1]
        try:
            return Intrinsics(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"]), d.get("depth_scale")
        except ValueError as e:
            raise DatasetError(f"{path or self.root}: intrinsics do not fit the images ({e})") from e

    def _timestamps(self) -> np.ndarray:
        try:
            if all("." in p.stem for p in self.rgb_paths):
                return np.array([float(p.stem) for p in self.rgb_paths])
        except ValueError:
            pass
        return np.arange(len(self.rgb_paths), dtype=np.float64) / 30.0

    def _poses_from(self):
        n = len(self.rgb_paths)
        path, folder = self.root / "poses.txt", self.root / "poses"
        if path.is_file():
            try:
                m = np.loadtxt(path, dtype=np.float64, ndmin=2)
                m = m.reshape(-1, 16)
            except ValueError as e:
                raise DatasetError(f"{path}: cannot parse poses ({e})") from e
            if len(m) != n:
                raise DatasetError(f"{path}: {len(m)} poses for {n} frames")
            return m.reshape(n, 4, 4)
        if folder.is_dir():
            poses = np.full((n, 4, 4), np.nan)
            for k, p in enumerate(self.rgb_paths):
                if (folder / f"{p.stem}.txt").is_file():
                    poses[k] = load_matrix(folder / f"{p.stem}.txt")
            return poses
        return None
