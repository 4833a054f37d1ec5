"""Microsoft 7-Scenes: ``seq-XX/frame-XXXXXX.color.png`` (640x480), ``.depth.png`` (uint16 mm,
65535 = invalid) and ``.pose.txt`` (4x4 T_wc). ``root`` is a scene folder (then ``sequence``
picks one, default the first ``seq-*``; ``sequence='all'`` chains them) or a ``seq-XX`` folder.
Default intrinsics fx=fy=585, cx=320, cy=240 (the depth camera's; colour and depth are not
registered in 7-Scenes, so colour is slightly misaligned). Timestamps are frame number / 30 Hz.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import DatasetError, FileRGBDDataset, Intrinsics, load_matrix, parse_intrinsics, read_depth, sorted_files

__all__ = ["SevenScenesDataset", "SEVENSCENES_INTRINSICS"]

SEVENSCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)


class SevenScenesDataset(FileRGBDDataset):
    """One (or every) sequence of a 7-Scenes scene."""
    depth_scale = 1000.0

    def __init__(self, root, *, sequence=None, intrinsics=None, depth_scale=1000.0, **options):
        super().__init__(root, **options)
        self.depth_scale = float(depth_scale)
        seqs = self._sequences(sequence)
        self.name = f"{self.root.name}/{seqs[0].name}" if len(seqs) == 1 and seqs[0] != self.root else self.root.name
        colour = [p for s in seqs for p in sorted_files(s, ["frame-*.color.png", "frame-*.color.jpg"])]
        if not colour:
            raise DatasetError(f"{self.root}: no frame-*.color.png files")
        self.rgb_paths = colour
        self.depth_paths = [p.with_name(p.name.split(".")[0] + ".depth.png") for p in colour]
        poses = self._poses_from(colour)
        K = parse_intrinsics(intrinsics, 640, 480) or SEVENSCENES_INTRINSICS
        self._setup(np.arange(len(colour), dtype=np.float64) / 30.0, poses, K)

    def _sequences(self, sequence) -> list[Path]:
        seqs = sorted(p for p in self.root.glob("seq-*") if p.is_dir())
        if not seqs:
            return [self.root]
        if sequence in (None, "all"):
            return seqs if sequence == "all" else seqs[:1]
        names = [sequence] if isinstance(sequence, (str, int)) else list(sequence)
        out = [self.root / (n if isinstance(n, str) else f"seq-{int(n):02d}") for n in names]
        for p in out:
            if not p.is_dir():
                raise DatasetError(f"{p}: sequence folder not found")
        return out

    def _poses_from(self, colour):
        files = [p.with_name(p.name.split(".")[0] + ".pose.txt") for p in colour]
        if not any(f.is_file() for f in files):
            return None
        poses = np.full((len(files), 4, 4), np.nan)
        for k, f in enumerate(files):
            if f.is_file():
                T = load_matrix(f)
                poses[k] = T if np.isfinite(T).all() else np.nan
        return poses

    def _read_depth(self, path):
        return read_depth(path, self.depth_scale, invalid=(65535,))
