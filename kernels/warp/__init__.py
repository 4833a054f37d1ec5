"""Warp kernels of plgslam: one module per op, one compiled kernel per dtype (float32/float64).

Imports numpy, torch and warp only; Warp is initialised on the first launch
(:func:`plgslam.kernels.warp._runtime.ensure_init`), never at import.
"""
