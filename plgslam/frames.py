"""Incoming frames: checked, depth brought to metres with unit and scale outliers flagged, and
carried from tracking to mapping as a :class:`Frame`."""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch

DEPTH_OUTLIER = 10.0                  #: a frame whose median depth is this many times off the running median
                                      #: of the frames before (or 1 / this) has its depth ignored, with a warning


@dataclass
class Frame:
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


class FrameCheck:
    """Checks frames of size ``height`` x ``width`` and brings them to ``device``. The first frame
    with depth decides the unit: a median above 20 means millimetres (a warning; every frame is
    then divided by 1000). A later frame whose median is more than :data:`DEPTH_OUTLIER` times off
    the running median is never rescaled: a warning names it, it joins :attr:`outliers`, and its
    depth is not used."""

    def __init__(self, height: int, width: int, device):
        self.height, self.width, self.device = height, width, device
        self.outliers: list[int] = []       #: frames whose depth was ignored
        self.medians: list[float] = []      #: median depth (m) of each frame whose depth was used
        self.unit = 1.0                     #: 1000 when the first frame's depth was millimetres

    def checked(self, rgb, depth) -> tuple[np.ndarray, np.ndarray]:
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

    def tensors(self, rgb: np.ndarray, depth: np.ndarray):
        """(rgb (H, W, 3) uint8, depth (H, W)) on the device."""
        return (torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device),
                torch.from_numpy(np.ascontiguousarray(depth)).to(self.device))

    def preview(self, rgb, depth):
        """:meth:`tensors` of a checked frame in the run's unit, changing nothing (before the first
        frame: millimetres if the median is above 20)."""
        rgb, depth = self.checked(rgb, depth)
        valid = depth[depth > 0]
        unit = self.unit_for(float(np.median(valid)) if valid.size else 0.0)
        return self.tensors(rgb, depth / np.float32(unit) if unit != 1.0 else depth)

    def unit_for(self, median: float) -> float:
        """The depth unit of a frame whose median depth is ``median``: the run's, decided by its
        first frame with depth (a median above 20 means millimetres)."""
        if self.medians or self.unit != 1.0:
            return self.unit
        return 1000.0 if median > 20.0 else 1.0

    def in_metres(self, depth: np.ndarray, i: int) -> np.ndarray:
        """(H, W) depth of frame ``i`` in metres, zeros if it is an outlier (see the class)."""
        valid = depth[depth > 0]
        if not valid.size:
            return depth
        med = float(np.median(valid))
        if self.unit_for(med) != self.unit:
            warnings.warn(f"frame {i}: median depth {med:.0f} looks like millimetres, not metres; dividing "
                          "this and every later frame by 1000", stacklevel=5)
            self.unit = 1000.0
        med /= self.unit
        if self.medians:
            ref = float(np.median(self.medians[-30:]))
            if not 1 / DEPTH_OUTLIER <= med / ref <= DEPTH_OUTLIER:
                self.outliers.append(i)
                warnings.warn(f"frame {i}: median depth {med:.3g} m is {med / ref:.3g} times the running median "
                              f"{ref:.3g} m (a depth unit or scale error?); its depth is ignored", stacklevel=5)
                return np.zeros_like(depth)
        self.medians.append(med)
        return depth / np.float32(self.unit) if self.unit != 1.0 else depth

    def state_dict(self) -> dict:
        return {"medians": list(self.medians), "unit": self.unit, "outliers": list(self.outliers)}

    def load_state_dict(self, st: dict) -> None:
        self.medians, self.unit, self.outliers = list(st["medians"]), st["unit"], list(st["outliers"])
