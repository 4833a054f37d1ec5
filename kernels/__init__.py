"""Kernel code of plgslam: pure-torch references, Warp and Taichi kernels.

Installed as ``plgslam.kernels``. Imports only numpy, torch, warp and taichi.
"""
