"""Memory layout of multi-level tri-plane features, shared by every backend.

All planes of all levels live in ONE channel-last buffer ``features`` of shape
(T, C): plane ``p`` of level ``l`` occupies rows ``offset[l, p] : offset[l, p] + H*W``
and texel (row r, column c) is row ``offset + r * W + c``. Planes per level, in order:

    0 "xy": columns along x, rows along y   (H = ny, W = nx)
    1 "xz": columns along x, rows along z   (H = nz, W = nx)
    2 "yz": columns along y, rows along z   (H = nz, W = ny)

Texel vertices sit on a regular lattice whose first and last vertex lie on the box
faces: a normalised coordinate u in [0, 1] maps to lattice coordinate u * (n - 1).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import torch

PLANE_NAMES = ("xy", "xz", "yz")
#: (column axis, row axis) of each plane
PLANE_AXES = ((0, 1), (0, 2), (1, 2))


@dataclass(frozen=True)
class PlaneLayout:
    """Resolutions of a multi-level tri-plane and where each plane sits in the buffer.

    Args:
        resolutions: per level, vertices per axis ``(nx, ny, nz)``, each >= 2.
        channels: feature channels C, the same for every level.
    """

    resolutions: tuple[tuple[int, int, int], ...]
    channels: int
    _meta_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        res = tuple(tuple(int(n) for n in r) for r in self.resolutions)
        object.__setattr__(self, "resolutions", res)
        if len(res) < 1:
            raise ValueError("PlaneLayout: resolutions must name at least one level, got none")
        for i, r in enumerate(res):
            if len(r) != 3 or min(r) < 2:
                raise ValueError(f"PlaneLayout: resolutions[{i}] must be 3 vertex counts >= 2, got {r}")
        if int(self.channels) < 1:
            raise ValueError(f"PlaneLayout: channels must be >= 1, got {self.channels}")

    @classmethod
    def from_box(cls, extent, voxel_sizes, channels: int = 32) -> "PlaneLayout":
        """Layout for a box of ``extent`` metres (3,) with one level per voxel size (m)."""
        ext = [float(e) for e in extent]
        res = tuple(tuple(max(2, math.ceil(e / float(v) - 1e-6) + 1) for e in ext) for v in voxel_sizes)
        return cls(res, channels)

    @property
    def num_levels(self) -> int:
        return len(self.resolutions)

    @property
    def num_planes(self) -> int:
        return 3 * self.num_levels

    @cached_property
    def plane_shapes(self) -> tuple[tuple[int, int], ...]:
        """(H, W) of every plane, level-major: [l0 xy, l0 xz, l0 yz, l1 xy, ...]."""
        shapes = []
        for r in self.resolutions:
            for a, b in PLANE_AXES:
                shapes.append((r[b], r[a]))
        return tuple(shapes)

    @cached_property
    def offsets(self) -> tuple[int, ...]:
        out, acc = [], 0
        for h, w in self.plane_shapes:
            out.append(acc)
            acc += h * w
        return tuple(out)

    @property
    def num_texels(self) -> int:
        h, w = self.plane_shapes[-1]
        return self.offsets[-1] + h * w

    @property
    def out_channels(self) -> int:
        """Width of the sampled feature vector: levels are concatenated."""
        return self.num_levels * self.channels

    def meta(self, device) -> torch.Tensor:
        """int32 (P, 3) table of [offset, H, W] per plane on ``device`` (cached)."""
        key = str(torch.device(device))
        t = self._meta_cache.get(key)
        if t is None:
            rows = [(o, h, w) for o, (h, w) in zip(self.offsets, self.plane_shapes)]
            t = torch.tensor(rows, dtype=torch.int32, device=device)
            self._meta_cache[key] = t
        return t

    def plane(self, features: torch.Tensor, level: int, plane: int) -> torch.Tensor:
        """View (H, W, C) of one plane of ``features`` (T, C)."""
        p = 3 * level + plane
        h, w = self.plane_shapes[p]
        o = self.offsets[p]
        return features[o : o + h * w].view(h, w, features.shape[-1])

    def init_features(self, std: float = 0.01, dtype=torch.float32, device="cpu", generator=None):
        """A (T, C) buffer of N(0, std^2) features."""
        return torch.randn(self.num_texels, self.channels, dtype=dtype, device=device, generator=generator) * std
