"""Taichi kernels of the plgslam ops (one module per op; runtime and launcher in ``_runtime``).

Importing this package neither imports nor initialises Taichi beyond silencing its import
banner (``ENABLE_TAICHI_HEADER_PRINT=0`` unless already set); :func:`_runtime.ensure`
initialises Taichi lazily on the first kernel call.
"""
import os

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
