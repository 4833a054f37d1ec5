"""SDF-to-density volume compositing in Taichi: a thread per ray, forward scan and a
hand-written reverse-scan backward (Taichi's autodiff through the scan is wrong).

.. math::
    g_k = \\mathrm{sigmoid}(-s_k/\\beta), \\ \\sigma_k = g_k/\\beta, \\
    T_k = e^{-\\sum_{m<k}\\sigma_m}, \\ w_k = T_k (1 - e^{-\\sigma_k})

Backward with :math:`a_k = \\bar d z_k + \\bar c \\cdot c_k + \\bar w_k`:

.. math::
    \\frac{\\partial L}{\\partial \\sigma_k} = a_k T_{k+1} - \\sum_{j>k} a_j w_j, \\quad
    \\frac{\\partial \\sigma}{\\partial s} = -\\frac{g(1-g)}{\\beta^2}, \\quad
    \\frac{\\partial \\sigma}{\\partial \\beta} = \\frac{g(1-g)s}{\\beta^3} - \\frac{g}{\\beta^2}
"""
import functools

import taichi as ti

from . import _runtime as rt

_nd = ti.types.ndarray


def sigmoid_func(D):
    @ti.func
    def sigmoid(x):
        """Overflow-free logistic function."""
        e = ti.exp(-ti.abs(x))
        r = D(1.0) / (D(1.0) + e)
        if x < 0:
            r = e * r
        return r

    return sigmoid


@functools.lru_cache(maxsize=None)
def forward(dtype, serial: bool) -> rt.Launcher:
    """Launcher(sdf (R, K), rgb (R, K, 3), z (R, K), beta (1,), depth (R,), color (R, 3),
    weights (R, K), trans (R, K) = T_k saved for the backward)."""
    D = rt.ti_dtype(dtype)
    sigmoid = sigmoid_func(D)

    @ti.kernel
    def composite_fwd(sdf: _nd(dtype=D, ndim=2), rgb: _nd(dtype=D, ndim=3), z: _nd(dtype=D, ndim=2),
                      beta: _nd(dtype=D, ndim=1), depth: _nd(dtype=D, ndim=1), color: _nd(dtype=D, ndim=2),
                      weights: _nd(dtype=D, ndim=2), trans: _nd(dtype=D, ndim=2)):
        ti.loop_config(serialize=serial)
        for r in range(sdf.shape[0]):
            b = beta[0]
            acc = D(0.0)
            d = D(0.0)
            col = ti.Vector.zero(D, 3)
            for k in range(sdf.shape[1]):
                sigma = sigmoid(-sdf[r, k] / b) / b
                t = ti.exp(-acc)
                w = t * (1 - ti.exp(-sigma))
                trans[r, k] = t
                weights[r, k] = w
                d += w * z[r, k]
                for i in ti.static(range(3)):
                    col[i] += w * rgb[r, k, i]
                acc += sigma
            depth[r] = d
            for i in ti.static(range(3)):
                color[r, i] = col[i]

    return rt.Launcher(composite_fwd)


@functools.lru_cache(maxsize=None)
def backward(dtype, serial: bool) -> rt.Launcher:
    """Launcher(sdf, rgb, z, beta, weights, trans, grad_depth (R,), grad_color (R, 3),
    grad_weights (R, K), grad_sdf (R, K), grad_rgb (R, K, 3), grad_beta (1,) zeros)."""
    D = rt.ti_dtype(dtype)
    sigmoid = sigmoid_func(D)

    @ti.kernel
    def composite_bwd(sdf: _nd(dtype=D, ndim=2), rgb: _nd(dtype=D, ndim=3), z: _nd(dtype=D, ndim=2),
                      beta: _nd(dtype=D, ndim=1), weights: _nd(dtype=D, ndim=2), trans: _nd(dtype=D, ndim=2),
                      gd: _nd(dtype=D, ndim=1), gc: _nd(dtype=D, ndim=2), gw: _nd(dtype=D, ndim=2),
                      gsdf: _nd(dtype=D, ndim=2), grgb: _nd(dtype=D, ndim=3), gbeta: _nd(dtype=D, ndim=1)):
        ti.loop_config(serialize=serial)
        for r in range(sdf.shape[0]):
            b = beta[0]
            gdr = gd[r]
            gcr = ti.Vector([gc[r, 0], gc[r, 1], gc[r, 2]])
            later = D(0.0)        # sum_{j>k} a_j w_j
            gb = D(0.0)
            k = sdf.shape[1] - 1
            while k >= 0:
                s = sdf[r, k]
                g = sigmoid(-s / b)
                sigma = g / b
                w = weights[r, k]
                a = gdr * z[r, k] + gw[r, k]
                for i in ti.static(range(3)):
                    a += gcr[i] * rgb[r, k, i]
                    grgb[r, k, i] = w * gcr[i]
                gsig = a * trans[r, k] * ti.exp(-sigma) - later
                later += a * w
                dg = g * (1 - g)
                gsdf[r, k] = -gsig * dg / (b * b)
                gb += gsig * (dg * s / (b * b * b) - g / (b * b))
                k -= 1
            ti.atomic_add(gbeta[0], gb)

    return rt.Launcher(composite_bwd)
