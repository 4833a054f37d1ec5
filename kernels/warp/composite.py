"""SDF-to-density volume compositing in Warp, with a hand-written backward (a thread per ray).

.. math::
    \\sigma_k = g_k / \\beta,\\ g_k = \\mathrm{sigmoid}(-s_k / \\beta), \\quad
    T_k = e^{-\\sum_{m<k}\\sigma_m}, \\quad w_k = T_k (1 - e^{-\\sigma_k})

Backward, with :math:`a_k = \\bar d z_k + \\bar c \\cdot c_k + \\bar w_k`:

.. math::
    \\frac{\\partial L}{\\partial \\sigma_k} = a_k T_{k+1} - \\sum_{j>k} a_j w_j, \\quad
    \\frac{\\partial \\sigma}{\\partial s} = -\\frac{g(1-g)}{\\beta^2}, \\quad
    \\frac{\\partial \\sigma}{\\partial \\beta} = \\frac{g(1-g)s}{\\beta^3} - \\frac{g}{\\beta^2}

The forward saves T_k; the backward scans each ray in reverse, keeping the suffix sum
(Warp's generated adjoint is wrong through this sequential scan, see DESIGN.md).
"""

import functools

import torch
import warp as wp

from . import _runtime as R


@functools.lru_cache(maxsize=None)
def density_func(D):
    @wp.func
    def density(s: D, b: D):
        """g = sigmoid(-s / b) and sigma = g / b."""
        g = D(1.0) / (D(1.0) + wp.exp(s / b))
        return g, g / b

    return density


@functools.lru_cache(maxsize=None)
def scan_func(D):
    """wp.func (s, b, acc) -> (T_k, w_k, acc'): one sample of the forward scan, ``acc`` the sum of
    sigma over the samples before it."""
    density = density_func(D)

    @wp.func
    def scan(s: D, b: D, acc: D):
        g, sigma = density(s, b)
        t = wp.exp(-acc)
        return t, t * (D(1.0) - wp.exp(-sigma)), acc + sigma

    return scan


@functools.lru_cache(maxsize=None)
def adjoint_func(D):
    """wp.func (s, b, t, a, suffix) -> (w, ds, dbeta, suffix'): one sample of the reverse scan, with
    T_k = ``t``, a_k = ``a`` and ``suffix`` = sum_{j>k} a_j w_j: the sample's weight, the gradients of
    its SDF and of beta, and the suffix for the sample before it."""
    density = density_func(D)

    @wp.func
    def adjoint(s: D, b: D, t: D, a: D, suffix: D):
        g, sigma = density(s, b)
        e = wp.exp(-sigma)
        w = t * (D(1.0) - e)
        d_sigma = a * t * e - suffix
        slope = g * (D(1.0) - g) / (b * b)
        return w, -d_sigma * slope, d_sigma * (slope * s / b - g / (b * b)), suffix + a * w

    return adjoint


@functools.lru_cache(maxsize=None)
def forward_kernel(D):
    """Kernel (sdf (R,K), rgb (R,K,3), z (R,K), beta (1,)) -> depth (R,), color (R,3), weights, trans (R,K)."""
    scan = scan_func(D)

    @wp.kernel(enable_backward=False, module="unique", name=f"composite_forward_{D.__name__}")
    def composite_forward(sdf: wp.array2d(dtype=D), rgb: wp.array3d(dtype=D), z: wp.array2d(dtype=D),
                          beta: wp.array(dtype=D), depth: wp.array(dtype=D), color: wp.array2d(dtype=D),
                          weights: wp.array2d(dtype=D), trans: wp.array2d(dtype=D)):
        r = wp.tid()
        b = beta[0]
        acc = D(0.0)  # sum of sigma over the samples before k
        d, c0, c1, c2 = D(0.0), D(0.0), D(0.0), D(0.0)
        for k in range(sdf.shape[1]):
            t, w, acc = scan(sdf[r, k], b, acc)
            trans[r, k] = t
            weights[r, k] = w
            d += w * z[r, k]
            c0 += w * rgb[r, k, 0]
            c1 += w * rgb[r, k, 1]
            c2 += w * rgb[r, k, 2]
        depth[r] = d
        color[r, 0] = c0
        color[r, 1] = c1
        color[r, 2] = c2

    return composite_forward


@functools.lru_cache(maxsize=None)
def backward_kernel(D):
    """Kernel: reverse scan per ray -> grad_sdf (R,K), grad_rgb (R,K,3), per-ray beta grads (R,)."""
    adjoint = adjoint_func(D)

    @wp.kernel(enable_backward=False, module="unique", name=f"composite_backward_{D.__name__}")
    def composite_backward(sdf: wp.array2d(dtype=D), rgb: wp.array3d(dtype=D), z: wp.array2d(dtype=D),
                           beta: wp.array(dtype=D), weights: wp.array2d(dtype=D), trans: wp.array2d(dtype=D),
                           grad_depth: wp.array(dtype=D), grad_color: wp.array2d(dtype=D),
                           grad_weights: wp.array2d(dtype=D), has_grad_weights: int,
                           grad_sdf: wp.array2d(dtype=D), grad_rgb: wp.array3d(dtype=D),
                           grad_beta_per_ray: wp.array(dtype=D)):
        r = wp.tid()
        b = beta[0]
        gd = grad_depth[r]
        gc0, gc1, gc2 = grad_color[r, 0], grad_color[r, 1], grad_color[r, 2]
        suffix = D(0.0)  # sum_{j>k} a_j w_j
        gb = D(0.0)
        K = sdf.shape[1]
        for i in range(K):
            k = K - 1 - i
            a = gd * z[r, k] + gc0 * rgb[r, k, 0] + gc1 * rgb[r, k, 1] + gc2 * rgb[r, k, 2]
            if has_grad_weights != 0:
                a += grad_weights[r, k]
            w, ds, db, suffix = adjoint(sdf[r, k], b, trans[r, k], a, suffix)
            grad_sdf[r, k] = ds
            gb += db
            grad_rgb[r, k, 0] = gc0 * w
            grad_rgb[r, k, 1] = gc1 * w
            grad_rgb[r, k, 2] = gc2 * w
        grad_beta_per_ray[r] = gb

    return composite_backward


def forward(sdf: torch.Tensor, rgb: torch.Tensor, z: torch.Tensor, beta: torch.Tensor):
    """sdf (R,K), rgb (R,K,3), z (R,K), beta () -> depth (R,), color (R,3), weights (R,K), trans (R,K)."""
    D = R.float_type(sdf, rgb, z, beta)
    n_rays, k = sdf.shape
    new = functools.partial(torch.empty, dtype=sdf.dtype, device=sdf.device)
    depth, color, weights, trans = new(n_rays), new(n_rays, 3), new(n_rays, k), new(n_rays, k)
    R.launch(forward_kernel(D), n_rays,
             [R.arr(sdf), R.arr(rgb), R.arr(z), R.arr(beta.reshape(1)), R.arr(depth), R.arr(color),
              R.arr(weights), R.arr(trans)], sdf.device)
    return depth, color, weights, trans


def backward(sdf, rgb, z, beta, weights, trans, grad_depth, grad_color, grad_weights):
    """Gradients (grad_sdf (R,K), grad_rgb (R,K,3), grad_beta ()) of the three outputs' grads.

    ``grad_weights`` may be None (no gradient reached the weights)."""
    D = R.float_type(sdf, rgb, z, beta, grad_depth, grad_color)
    n_rays = sdf.shape[0]
    grad_sdf = torch.empty(sdf.shape, dtype=sdf.dtype, device=sdf.device)
    grad_rgb = torch.empty(rgb.shape, dtype=sdf.dtype, device=sdf.device)
    per_ray = torch.empty(n_rays, dtype=sdf.dtype, device=sdf.device)
    has_gw = grad_weights is not None
    R.launch(backward_kernel(D), n_rays,
             [R.arr(sdf), R.arr(rgb), R.arr(z), R.arr(beta.reshape(1)), R.arr(weights), R.arr(trans),
              R.arr(grad_depth), R.arr(grad_color), None if grad_weights is None else R.arr(grad_weights), int(has_gw),
              R.arr(grad_sdf), R.arr(grad_rgb), R.arr(per_ray)], sdf.device)
    return grad_sdf, grad_rgb, per_ray.sum()
