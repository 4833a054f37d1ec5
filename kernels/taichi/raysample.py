"""Sample depths along rays in Taichi: a thread per ray, stratified and surface samples
drawn with the reference's 32-bit hash and merged in-kernel (both lists are sorted).

For ray r, sample k of K = K_s + K_d with xi_k = hash(key, r K + k) / 2^24:

.. math::
    z_k = n_r + \\frac{k + \\xi_k}{K_s} (f_r - n_r), \\quad
    z_j = lo_r + \\frac{j + \\xi_{K_s + j}}{K_d} (hi_r - lo_r)

with lo, hi the surface band clipped to [n, f] (the whole [n, f] where depth <= 0).
The hash constants equal ``plgslam.kernels.reference.raysample`` (tests check this).
"""
import functools

import taichi as ti

from . import _runtime as rt

HASH_MUL = 0x45D9F3B
_nd = ti.types.ndarray


def _jitter(D, jitter: bool):
    @ti.func
    def xi(key, idx):
        """Uniform [0, 1) from the hash of u32 ``idx`` xor ``key`` (0.5 without jitter)."""
        r = D(0.5)
        if ti.static(jitter):
            x = idx ^ key
            x = ((x >> 16) ^ x) * ti.u32(HASH_MUL)
            x = ((x >> 16) ^ x) * ti.u32(HASH_MUL)
            x = (x >> 16) ^ x
            r = ti.cast(x >> 8, D) * D(1.0 / 16777216.0)
        return r

    return xi


@functools.lru_cache(maxsize=None)
def sample(dtype, jitter: bool, serial: bool) -> rt.Launcher:
    """Launcher(depth (R,), near (R,), far (R,), out (R, K_s + K_d), K_s i32, K_d i32,
    band float, key u32)."""
    D = rt.ti_dtype(dtype)
    xi = _jitter(D, jitter)

    @ti.kernel
    def raysample(depth: _nd(dtype=D, ndim=1), near: _nd(dtype=D, ndim=1), far: _nd(dtype=D, ndim=1),
                  out: _nd(dtype=D, ndim=2), ks: ti.i32, kd: ti.i32, band: D, key: ti.u32):
        ti.loop_config(serialize=serial)
        for r in range(depth.shape[0]):
            n, f, d = near[r], far[r], depth[r]
            lo, hi = n, f
            if d > 0:
                lo = ti.min(ti.max(d - band, n), f)
                hi = ti.min(ti.max(d + band, n), f)
            row = ti.cast(r, ti.u32) * ti.cast(ks + kd, ti.u32)
            i, j = 0, 0
            za = n + xi(key, row) / ks * (f - n)
            zb = lo + xi(key, row + ti.cast(ks, ti.u32)) / kd * (hi - lo)
            for o in range(ks + kd):
                if j >= kd or (i < ks and za <= zb):
                    out[r, o] = za
                    i += 1
                    za = n + (ti.cast(i, D) + xi(key, row + ti.cast(i, ti.u32))) / ks * (f - n)
                else:
                    out[r, o] = zb
                    j += 1
                    zb = lo + (ti.cast(j, D) + xi(key, row + ti.cast(ks + j, ti.u32))) / kd * (hi - lo)

    return rt.Launcher(raysample)
