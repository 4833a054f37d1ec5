"""Backend registry: which kernel backends exist, and lazy lookup of an op's implementation.

Nothing is imported or initialised until an op is first called with that backend.
"""
from __future__ import annotations

import functools
import importlib
import importlib.util
import os

import torch

BACKENDS = ("torch", "warp", "taichi")
OPS = {  # op function name -> module name (the same in kernels/*/ and bindings/*/)
    "triplane_sample": "triplane",
    "sample_along_rays": "raysample",
    "composite": "composite",
    "render_loss": "render_loss",
    "smoothness_loss": "smoothness",
    "odometry_normal_equations": "odometry",
    "odometry_pose_update": "odometry",
    "odometry_residual_histogram": "odometry",
    "odometry_noise_scales": "odometry",
}
_PACKAGE = __name__.rsplit(".", 1)[0]                     # plgslam.bindings
_KERNELS = _PACKAGE.rsplit(".", 1)[0] + ".kernels"         # plgslam.kernels
_REQUIRES = {"warp": ("warp",), "taichi": ("taichi", "dill")}
_INSTALL_HINT = {
    "warp": "pip install warp-lang",
    "taichi": "pip install taichi dill",
}
#: preference order of backend="auto" per device type and op ("*": the rest), from the
#: measured benchmarks (benchmarks/README.md); override with PLGSLAM_BACKEND
AUTO_ORDER = {
    "cuda": {"triplane_sample": ("taichi", "warp", "torch"), "*": ("warp", "taichi", "torch")},
    "cpu": {"triplane_sample": ("warp", "torch"), "sample_along_rays": ("warp", "torch"),
            "odometry_normal_equations": ("warp", "torch"), "odometry_pose_update": ("warp", "torch"),
            "odometry_residual_histogram": ("warp", "torch"), "odometry_noise_scales": ("warp", "torch"),
            "*": ("torch",)},
}
_cache: dict = {}


def _module_name(backend: str, op_module: str) -> str:
    if backend == "torch":
        return f"{_KERNELS}.reference.{op_module}"
    return f"{_PACKAGE}.{backend}.{op_module}"


@functools.lru_cache(maxsize=None)
def _missing_packages(backend: str) -> tuple[str, ...]:
    """(Cached, as is :func:`_has_binding`: an op call must not search the import path, ~1 ms.)"""
    return tuple(m for m in _REQUIRES.get(backend, ()) if importlib.util.find_spec(m) is None)


@functools.lru_cache(maxsize=None)
def _has_binding(backend: str, op_module: str) -> bool:
    try:
        return importlib.util.find_spec(_module_name(backend, op_module)) is not None
    except ModuleNotFoundError:
        return False


def available_backends(op: str | None = None) -> list[str]:
    """Backends whose packages are installed and whose bindings exist (for ``op``, or all ops)."""
    mods = [OPS[op]] if op else list(OPS.values())
    return [b for b in BACKENDS if not _missing_packages(b) and all(_has_binding(b, m) for m in mods)]


def resolve_backend(backend: str, device: torch.device, op: str | None = None) -> str:
    """Turn ``"auto"`` (or an explicit name) into a usable backend name, or raise."""
    if not isinstance(backend, str) or backend not in BACKENDS + ("auto",):
        raise ValueError(f"backend must be one of {('auto',) + BACKENDS}, got {backend!r}")
    if backend == "auto":
        backend = os.environ.get("PLGSLAM_BACKEND", "auto")
        if backend != "auto":
            return resolve_backend(backend, device, op)
        usable = available_backends(op)
        order = AUTO_ORDER.get(torch.device(device).type, {})
        for b in order.get(op, order.get("*", ("torch",))):
            if b in usable:
                return b
        return "torch"
    missing = list(_missing_packages(backend))
    if missing:
        raise RuntimeError(f"backend={backend!r} needs the Python package(s) {missing}: {_INSTALL_HINT[backend]}")
    if op is not None and not _has_binding(backend, OPS[op]):
        raise RuntimeError(f"backend={backend!r} has no implementation of {op}; use backend='torch'")
    return backend


def get_op(op: str, backend: str, device) -> callable:
    """The implementation of ``op`` for ``backend`` on ``device`` (imported on first use)."""
    name = resolve_backend(backend, device, op)
    key = (op, name)
    fn = _cache.get(key)
    if fn is None:
        fn = getattr(importlib.import_module(_module_name(name, OPS[op])), op)
        _cache[key] = fn
    return fn
