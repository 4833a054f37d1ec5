"""Warp kernels of plgslam: one module per op, one compiled kernel per dtype (float32/float64).

Imports numpy, torch and warp only; Warp is initialised on the first launch
(:func:`plgslam.kernels.warp._runtime.ensure_init`), never at import. One kernel source runs on
CPU and CUDA; CUDA launches go on torch's current stream.

Measured on the 2-core dev CPU (warp-lang 1.19.0, torch 2.13, other jobs running):
cold-cache first launch 2.6-4.3 s for the first kernel of a process (Warp builds its
headers), 0.15-0.5 s for each further kernel, 2-20 ms from a warm cache; see
``_runtime.COMPILE_SECONDS`` for the figures of a run.
"""
