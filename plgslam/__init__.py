"""plgslam: neural RGB-D SLAM with progressive local tri-planes (PLGSLAM, CVPR 2024).

Importing is cheap: torch, Warp and Taichi load only when something that needs them is used.
Imported before torch, it has torch's OpenMP workers wait passively (see :mod:`plgslam.host_threads`).
"""
from __future__ import annotations

import importlib

from .host_threads import wait_passively

wait_passively()

__version__ = "0.1.0"
_LAZY = {
    "ops": ("plgslam.ops", None),
    "SLAM": ("plgslam.slam", "SLAM"),
    "SLAMConfig": ("plgslam.config", "SLAMConfig"),
    "load_config": ("plgslam.config", "load_config"),
    "datasets": ("plgslam.datasets", None),
    "eval": ("plgslam.eval", None),
}


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'plgslam' has no attribute {name!r}")
    mod, attr = _LAZY[name]
    m = importlib.import_module(mod)
    value = m if attr is None else getattr(m, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
