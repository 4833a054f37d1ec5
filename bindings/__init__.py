"""Autograd wrappers of the kernels, one module per op and backend, and the backend registry.

Installed as ``plgslam.bindings``. Imports only ``plgslam.kernels`` (and torch, warp, taichi).
"""
from .registry import available_backends, get_op, resolve_backend

__all__ = ["available_backends", "get_op", "resolve_backend"]
