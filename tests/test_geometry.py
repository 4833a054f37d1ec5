"""Rigid-body helpers: so3_exp (vs SciPy), pose updates, inversion, transforms, orthonormalisation."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from plgslam.geometry import apply_delta, invert, orthonormalize, skew, so3_exp, so3_log, transform

from _common import seeded


def _random_poses(n, gen, dtype=torch.float64):
    w = torch.randn(n, 3, generator=gen, dtype=dtype)
    T = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
    T[:, :3, :3] = so3_exp(w)
    T[:, :3, 3] = torch.randn(n, 3, generator=gen, dtype=dtype)
    return T


def test_skew_is_cross_product():
    g = seeded(0)
    a, b = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g)
    torch.testing.assert_close((skew(a) @ b[..., None])[..., 0], torch.linalg.cross(a, b))


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 0.5, 2.0, 3.1])
def test_so3_exp_matches_scipy_and_is_orthonormal(scale):
    g = seeded(1)
    w = torch.randn(64, 3, generator=g, dtype=torch.float64)
    w = w / w.norm(dim=-1, keepdim=True) * scale * torch.rand(64, 1, generator=g, dtype=torch.float64)
    R = so3_exp(w)
    ref = Rotation.from_rotvec(w.numpy()).as_matrix()
    np.testing.assert_allclose(R.numpy(), ref, atol=1e-12, rtol=0)
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.det(R), torch.ones(64, dtype=torch.float64), atol=1e-12, rtol=0)


def test_so3_exp_float32_matches_scipy():
    w = torch.randn(100, 3, generator=seeded(2))
    np.testing.assert_allclose(so3_exp(w).numpy(), Rotation.from_rotvec(w.double().numpy()).as_matrix(), atol=2e-6)


def test_so3_exp_exact_at_zero_and_batched_shape():
    for dtype in (torch.float32, torch.float64):
        R = so3_exp(torch.zeros(2, 4, 3, dtype=dtype))
        assert R.shape == (2, 4, 3, 3) and R.dtype == dtype
        assert torch.equal(R, torch.eye(3, dtype=dtype).expand(2, 4, 3, 3))


def test_so3_exp_gradient_at_zero_is_the_generator():
    # d/dw_i <exp(w), M> at w = 0 is <skew(e_i), M>: finite (no NaN from the unused branch)
    M = torch.randn(3, 3, generator=seeded(3), dtype=torch.float64)
    w = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    (so3_exp(w) * M).sum().backward()
    want = torch.stack([(skew(e) * M).sum() for e in torch.eye(3, dtype=torch.float64)])
    assert torch.isfinite(w.grad).all()
    torch.testing.assert_close(w.grad, want)
    w32 = torch.zeros(3, requires_grad=True)
    (so3_exp(w32) * M.float()).sum().backward()
    assert torch.isfinite(w32.grad).all()
    torch.testing.assert_close(w32.grad.double(), want, atol=1e-5, rtol=1e-5)


def test_apply_delta_semantics():
    T = _random_poses(6, seeded(4))
    d = torch.randn(6, 6, generator=seeded(5), dtype=torch.float64) * 0.1
    out = apply_delta(T, d)
    torch.testing.assert_close(out[:, :3, :3], T[:, :3, :3] @ so3_exp(d[:, :3]))
    torch.testing.assert_close(out[:, :3, 3], T[:, :3, 3] + d[:, 3:])
    torch.testing.assert_close(out[:, 3], T[:, 3])
    assert torch.equal(apply_delta(T, torch.zeros(6, 6, dtype=torch.float64)), T)
    # T is not modified in place
    assert not torch.equal(out, T)


def test_apply_delta_round_trip():
    T = _random_poses(4, seeded(6))
    d = torch.randn(4, 6, generator=seeded(7), dtype=torch.float64) * 0.2
    back = apply_delta(apply_delta(T, d), -d)          # exp(w) exp(-w) = I, t + v - v = t
    torch.testing.assert_close(back, T, atol=1e-12, rtol=0)


def test_invert_and_transform_round_trip():
    g = seeded(8)
    T = _random_poses(5, g)
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    torch.testing.assert_close(invert(T) @ T, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(T @ invert(T), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(invert(T), torch.linalg.inv(T), atol=1e-12, rtol=0)
    p = torch.randn(5, 3, generator=g, dtype=torch.float64)
    q = transform(T, p)                                  # (N, 4, 4) with (N, 3)
    hom = torch.cat([p, torch.ones(5, 1, dtype=torch.float64)], -1)
    torch.testing.assert_close(q, (T @ hom[..., None])[:, :3, 0])
    torch.testing.assert_close(transform(invert(T), q), p, atol=1e-12, rtol=0)
    # a single pose applied to many points
    pts = torch.randn(100, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(transform(invert(T[0]), transform(T[0], pts)), pts, atol=1e-12, rtol=0)


def test_orthonormalize_fixes_perturbed_rotation():
    g = seeded(9)
    T = _random_poses(8, g)
    noisy = T.clone()
    noisy[:, :3, :3] += 1e-3 * torch.randn(8, 3, 3, generator=g, dtype=torch.float64)
    out = orthonormalize(noisy)
    R = out[:, :3, :3]
    eye = torch.eye(3, dtype=torch.float64).expand(8, 3, 3)
    assert (noisy[:, :3, :3].transpose(-1, -2) @ noisy[:, :3, :3] - eye).abs().max() > 1e-4
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.det(R), torch.ones(8, dtype=torch.float64), atol=1e-12, rtol=0)
    assert (R - T[:, :3, :3]).abs().max() < 3e-3          # close to the clean rotation
    assert torch.equal(out[:, :3, 3], noisy[:, :3, 3]) and torch.equal(out[:, 3], noisy[:, 3])
    assert not torch.equal(out, noisy)                     # input not modified
    # an exact rotation is a fixed point
    torch.testing.assert_close(orthonormalize(T), T, atol=1e-12, rtol=0)


def test_orthonormalize_reflection_gives_proper_rotation_and_keeps_dtype():
    T = torch.eye(4)
    T[0, 0] = -1.0                                         # det -1
    T[1, 1] = 1.01
    out = orthonormalize(T)
    assert out.dtype == torch.float32
    assert torch.det(out[:3, :3].double()).item() == pytest.approx(1.0, abs=1e-6)
    R = out[:3, :3].double()
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-6, rtol=0)


def test_so3_log_inverts_so3_exp():
    g = torch.Generator().manual_seed(3)
    for angle in (1e-8, 1e-3, 0.5, 2.5):                                  # below pi: the log is unique
        w = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0) * angle
        torch.testing.assert_close(so3_log(so3_exp(w)), w, rtol=1e-6, atol=1e-12)

