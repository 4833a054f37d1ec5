"""Depth samples along rays in Warp: stratified plus surface samples, merged sorted (a thread per ray).

The jitter is the counter hash of :mod:`plgslam.kernels.reference.raysample` (key from
``seed_key(seed)``, index ``ray * K + k`` mod 2^32), so every backend draws the same samples.
Both sample lists of a ray are ascending by construction, so one merge sorts them.
"""

import functools

import torch
import warp as wp

from . import _runtime as R

_MUL = wp.constant(wp.uint32(0x45D9F3B))
_S16 = wp.constant(wp.uint32(16))
_S8 = wp.constant(wp.uint32(8))


@functools.lru_cache(maxsize=None)
def _jitter(D):
    @wp.func
    def jitter(key: wp.uint32, idx: wp.uint32, on: int):
        """xi in [0, 1): the 24 high bits of the hash of idx ^ key, or 0.5 when ``on`` is 0."""
        if on == 0:
            return D(0.5)
        x = idx ^ key
        x = ((x >> _S16) ^ x) * _MUL
        x = ((x >> _S16) ^ x) * _MUL
        x = (x >> _S16) ^ x
        return D(x >> _S8) * D(1.0 / 16777216.0)

    return jitter


@functools.lru_cache(maxsize=None)
def sample_kernel(D):
    """Kernel (depth, near, far (R,), key, K_s, K_d, band, jitter) -> out (R, K_s + K_d) sorted."""
    jitter = _jitter(D)

    @wp.func
    def stratum(lo: D, hi: D, k: int, n: int, xi: D):
        return lo + (D(k) + xi) / D(n) * (hi - lo)

    @wp.kernel(enable_backward=False, module="unique", name=f"sample_along_rays_{D.__name__}")
    def sample_along_rays(depth: wp.array(dtype=D), near: wp.array(dtype=D), far: wp.array(dtype=D),
                          key: wp.uint32, n_strat: int, n_surf: int, band: D, use_jitter: int,
                          out: wp.array2d(dtype=D)):
        r = wp.tid()
        n, f, d = near[r], far[r], depth[r]
        valid = d > D(0.0)  # a missing depth spreads the surface samples over [near, far]
        lo = wp.where(valid, wp.min(wp.max(d - band, n), f), n)
        hi = wp.where(valid, wp.min(wp.max(d + band, n), f), f)
        base = wp.uint32(r) * wp.uint32(n_strat + n_surf)
        i, j = int(0), int(0)
        zd = D(0.0)
        zs = stratum(n, f, 0, n_strat, jitter(key, base, use_jitter))
        if n_surf > 0:
            zd = stratum(lo, hi, 0, n_surf, jitter(key, base + wp.uint32(n_strat), use_jitter))
        for k in range(n_strat + n_surf):
            if j >= n_surf or (i < n_strat and zs <= zd):
                out[r, k] = zs
                i += 1
                if i < n_strat:
                    zs = stratum(n, f, i, n_strat, jitter(key, base + wp.uint32(i), use_jitter))
            else:
                out[r, k] = zd
                j += 1
                if j < n_surf:
                    zd = stratum(lo, hi, j, n_surf, jitter(key, base + wp.uint32(n_strat + j), use_jitter))

    return sample_along_rays


def sample(depth: torch.Tensor, near: torch.Tensor, far: torch.Tensor, n_stratified: int, n_surface: int,
           band: float, key: int, jitter: bool) -> torch.Tensor:
    """depth, near, far (R,) -> (R, K_s + K_d) sorted depths; ``key`` is ``seed_key(seed)``."""
    D = R.float_type(depth, near, far)
    out = torch.empty(depth.shape[0], n_stratified + n_surface, dtype=depth.dtype, device=depth.device)
    R.launch(sample_kernel(D), depth.shape[0],
             [R.arr(depth), R.arr(near), R.arr(far), wp.uint32(key), n_stratified, n_surface, D(band),
              int(jitter), R.arr(out)], depth.device)
    return out
