"""ScanNet exported frames (NICE-SLAM layout): ``color/<i>.jpg`` (1296x968), ``depth/<i>.png``
(640x480 uint16 mm), ``pose/<i>.txt`` (4x4 T_wc; rows of ``-inf`` mark lost tracking -> NaN)
and ``intrinsic/intrinsic_color.txt`` (4x4). The scene folder may hold these directly or in
``frames/``. Colour is resized to the depth size and the colour intrinsics are scaled to match
(falls back to ``intrinsic_depth.txt`` when there is no colour intrinsic file).
Timestamps are frame numbers / 30 Hz.
"""
from __future__ import annotations

import cv2
import numpy as np

from .base import (DatasetError, FileRGBDDataset, Intrinsics, image_size, load_matrix, numeric_key,
                   parse_intrinsics, read_rgb, sorted_files)

__all__ = ["ScanNetDataset"]


class ScanNetDataset(FileRGBDDataset):
    """A ScanNet scene folder (``scans/scene0000_00`` or its ``frames/`` subfolder)."""
    depth_scale = 1000.0

    def __init__(self, root, *, intrinsics=None, depth_scale=1000.0, **options):
        super().__init__(root, **options)
        base = self.root / "frames" if (self.root / "frames" / "color").is_dir() else self.root
        self.depth_scale = float(depth_scale)
        self.rgb_paths = sorted_files(base / "color", ["*.jpg", "*.png"], numeric_key)
        self.depth_paths = sorted_files(base / "depth", ["*.png"], numeric_key)
        if len(self.rgb_paths) != len(self.depth_paths):
            raise DatasetError(f"{base}: {len(self.rgb_paths)} colour but {len(self.depth_paths)} depth images")
        if not self.rgb_paths:
            raise DatasetError(f"{base}: no frames in color/ and depth/")
        self._depth_size = image_size(self.depth_paths[0])
        K = parse_intrinsics(intrinsics, *self._depth_size) or self._intrinsics(base)
        poses = self._poses_from(base)
        self._setup(np.array([numeric_key(p)[0] for p in self.rgb_paths]) / 30.0, poses, K)

    def _intrinsics(self, base) -> Intrinsics:
        col, dep = base / "intrinsic" / "intrinsic_color.txt", base / "intrinsic" / "intrinsic_depth.txt"
        if col.is_file():
            K = load_matrix(col)
            return Intrinsics.from_K(K[:3, :3], *image_size(self.rgb_paths[0])).scaled(self._depth_size)
        if dep.is_file():
            return Intrinsics.from_K(load_matrix(dep)[:3, :3], *self._depth_size)
        raise DatasetError(f"{base / 'intrinsic'}: no intrinsic_color.txt or intrinsic_depth.txt")

    def _poses_from(self, base):
        folder = base / "pose"
        if not folder.is_dir():
            return None
        poses = np.full((len(self.rgb_paths), 4, 4), np.nan)
        for k, p in enumerate(self.rgb_paths):
            f = folder / f"{p.stem}.txt"
            if f.is_file():
                T = load_matrix(f)
                poses[k] = T if np.isfinite(T).all() else np.nan
        return poses

    def _read(self, k):
        rgb = read_rgb(self.rgb_paths[k])
        if rgb.shape[1::-1] != self._depth_size:
            rgb = cv2.resize(rgb, self._depth_size, interpolation=cv2.INTER_AREA)
        return rgb, self._read_depth(self.depth_paths[k]), f"{self.rgb_paths[k]} / {self.depth_paths[k].name}"
