"""Bundle-adjustment terms on a synthetic pair with exact depth and poses: neural warping,
reprojection, and SIFT matching."""
import numpy as np
import pytest
import torch

from plgslam.datasets import SyntheticScene
from plgslam.features import match_pair, sift_features
from plgslam.geometry import apply_delta
from plgslam.geometry import project
from plgslam.losses import bilinear, reprojection_loss, warping_loss
from plgslam.render import pixel_dirs, rays_world

from _common import seeded

PERTURBATIONS = [
    [0.02, 0, 0, 0, 0, 0], [0, -0.02, 0, 0, 0, 0], [0, 0, 0.02, 0, 0, 0],
    [0, 0, 0, 0.03, 0, 0], [0, 0, 0, 0, -0.03, 0], [0, 0, 0, 0, 0, 0.05],
]


@pytest.fixture(scope="module")
def pair():
    ds = SyntheticScene(width=64, height=48, n_frames=4)
    a, b = ds[0], ds[2]
    K = torch.tensor(ds.intrinsics.K, dtype=torch.float32)
    poses = torch.tensor(np.stack([a.pose, b.pose]), dtype=torch.float32)
    imgs = [(torch.from_numpy(f.rgb).float() / 255, torch.from_numpy(f.depth)) for f in (a, b)]
    return K, poses, imgs


def _warp(pair, poses):
    """Rays of every pixel of frame 0 rendered with the GT depth and colour, warped into frame 1."""
    K, _, imgs = pair
    h, w = imgs[0][1].shape
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    uv = torch.stack([xs, ys], -1).reshape(-1, 2).float()
    r = {"depth": imgs[0][1].reshape(-1), "color": imgs[0][0].reshape(-1, 3)}
    which = torch.zeros(len(uv), dtype=torch.long)
    o, d = rays_world(poses[which], pixel_dirs(uv, K))
    lc, ld = warping_loss(r, o, d, which, torch.tensor([1, 0]), poses, imgs, K)
    return float(lc), float(ld)


def test_bilinear_is_exact_at_pixel_centres_and_interpolates():
    img = torch.arange(12.0).view(3, 4, 1)
    uv = torch.tensor([[0.0, 0.0], [3.0, 2.0], [1.0, 1.0], [1.5, 0.0], [2.0, 0.5]])
    torch.testing.assert_close(bilinear(img, uv)[:, 0], torch.tensor([0.0, 11.0, 5.0, 1.5, 4.0]))


def test_project_inverts_backprojection(pair):
    K, poses, imgs = pair
    uv = torch.tensor([[3.0, 4.0], [40.0, 30.0], [63.0, 47.0]])
    z = imgs[0][1][uv[:, 1].long(), uv[:, 0].long()]
    o, d = rays_world(poses[0], pixel_dirs(uv, K))
    uv2, z2 = project(K, poses[0], o + z[:, None] * d)
    torch.testing.assert_close(uv2, uv, atol=1e-3, rtol=0)
    torch.testing.assert_close(z2, z, atol=1e-5, rtol=0)


def test_warping_loss_small_at_exact_poses_and_grows_with_error(pair):
    _, poses, _ = pair
    c0, d0 = _warp(pair, poses)
    # not exactly 0: bilinear resampling of a textured 64x48 image and occlusions
    assert c0 < 0.08 and d0 < 0.005                 # measured 0.045 and 0.0027 (m)
    for dl in PERTURBATIONS:
        p = poses.clone()
        p[1] = apply_delta(poses[1], torch.tensor(dl))
        c, d = _warp(pair, p)
        assert c > 1.3 * c0 and d > 2.5 * d0, (dl, c, d)   # measured >= 1.5x and >= 3.6x


def test_warping_loss_is_differentiable_and_descends(pair):
    _, poses, imgs = pair
    K = pair[0]
    delta = torch.tensor([0.0, 0.0, 0.0, 0.03, 0.0, 0.0], requires_grad=True)
    h, w = imgs[0][1].shape
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    uv = torch.stack([xs, ys], -1).reshape(-1, 2).float()
    r = {"depth": imgs[0][1].reshape(-1), "color": imgs[0][0].reshape(-1, 3)}
    which = torch.zeros(len(uv), dtype=torch.long)
    p = torch.stack([poses[0], apply_delta(poses[1], delta)])
    o, d = rays_world(p[which], pixel_dirs(uv, K))
    _, ld = warping_loss(r, o, d, which, torch.tensor([1, 0]), p, imgs, K)
    ld.backward()
    assert torch.isfinite(delta.grad).all() and delta.grad[3] > 0   # pushes the x error back to 0


def test_warping_loss_without_partner_is_zero(pair):
    K, poses, imgs = pair
    r = {"depth": torch.ones(5, requires_grad=True), "color": torch.rand(5, 3)}
    o, d = torch.zeros(5, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(5, 3)
    lc, ld = warping_loss(r, o, d, torch.zeros(5, dtype=torch.long), torch.tensor([-1, -1]), poses, imgs, K)
    assert lc.item() == 0.0 and ld.item() == 0.0 and lc.requires_grad


def _exact_matches(pair, n=200):
    """Correspondences from GT depth: points in camera 0 and their exact pixels in camera 1."""
    K, poses, imgs = pair
    g = seeded(0)
    uv = torch.stack([torch.randint(0, 64, (n,), generator=g), torch.randint(0, 48, (n,), generator=g)], -1).float()
    z = imgs[0][1][uv[:, 1].long(), uv[:, 0].long()]
    P = pixel_dirs(uv, K) * z[:, None]
    uv_b, zb = project(K, poses[1], (poses[0, :3, :3] @ P.T).T + poses[0, :3, 3])
    return P, uv_b


def test_reprojection_loss_zero_at_exact_poses_and_grows(pair):
    K, poses, _ = pair
    m = {(3, 7): _exact_matches(pair)}
    slot = {3: 0, 7: 1}
    assert float(reprojection_loss(m, slot, poses, K)) < 1e-6
    prev = 0.0
    for s in (0.005, 0.01, 0.02):                             # monotone in the size of the error
        p = poses.clone()
        p[1] = apply_delta(poses[1], torch.tensor([s, 0, 0, s, 0, 0]))
        l = float(reprojection_loss(m, slot, p, K))
        assert l > prev + 1e-3
        prev = l
    # pairs whose keyframes are not in the window, or without matches, are ignored
    assert float(reprojection_loss({(3, 9): m[(3, 7)], (3, 7): None}, slot, poses, K)) == 0.0
    assert float(reprojection_loss({}, slot, poses, K)) == 0.0


def test_reprojection_loss_gradient_moves_pose_back(pair):
    K, poses, _ = pair
    m = {(0, 1): _exact_matches(pair)}
    delta = torch.tensor([0.0, 0.0, 0.0, 0.02, 0.0, 0.0], requires_grad=True)
    p = torch.stack([poses[0], apply_delta(poses[1], delta)])
    reprojection_loss(m, {0: 0, 1: 1}, p, K).backward()
    assert delta.grad[3] > 0 and delta.grad[3].abs() > delta.grad[4:].abs().max()


@pytest.fixture(scope="module")
def sift_pair():
    ds = SyntheticScene(width=160, height=120, n_frames=6)
    return ds, ds[0], ds[3]


def test_sift_match_pair_consistent_with_gt_poses(sift_pair):
    ds, a, b = sift_pair
    K = ds.intrinsics.K
    fa, fb = sift_features(a.rgb, a.depth, 500), sift_features(b.rgb, b.depth, 500)
    assert fa.uv.shape[1] == 2 and fa.desc.shape == (len(fa.uv), 128) and fa.depth.shape == (len(fa.uv),)
    m = match_pair(fa, fb, K)
    assert m is not None
    P, uv_b = m[0].double().numpy(), m[1].double().numpy()
    assert len(P) >= 12 and P.shape[1] == 3 and uv_b.shape == (len(P), 2) and (P[:, 2] > 0).all()
    xw = P @ a.pose[:3, :3].T + a.pose[:3, 3]
    pc = (xw - b.pose[:3, 3]) @ b.pose[:3, :3]
    uv = np.stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]], 1)
    err = np.linalg.norm(uv - uv_b, axis=1)
    # measured: median 0.19 px, 95th percentile 1.5 px, max 2.2 px (keypoint depth read at the rounded pixel)
    assert np.median(err) < 0.5
    assert np.mean(err < 2.0) >= 0.9
    assert err.max() < 3.0                                   # the RANSAC threshold
    # the same matches give a small reprojection loss at the GT poses, a larger one off them
    Kt = torch.tensor(K, dtype=torch.float32)
    poses = torch.tensor(np.stack([a.pose, b.pose]), dtype=torch.float32)
    l0 = float(reprojection_loss({(0, 1): m}, {0: 0, 1: 1}, poses, Kt))
    p = poses.clone()
    p[1] = apply_delta(poses[1], torch.tensor([0.02, 0, 0, 0.03, 0, 0]))
    assert l0 < 0.5 and float(reprojection_loss({(0, 1): m}, {0: 0, 1: 1}, p, Kt)) > 5 * l0


def test_sift_no_features_and_no_depth():
    blank = np.zeros((60, 80, 3), np.uint8)
    f = sift_features(blank, np.ones((60, 80), np.float32))
    assert f.uv.shape == (0, 2) and f.desc.shape == (0, 128)
    assert match_pair(f, f, np.eye(3)) is None


def test_sift_match_pair_rejects_keypoints_without_depth(sift_pair):
    ds, a, b = sift_pair
    fa = sift_features(a.rgb, np.zeros_like(a.depth), 500)       # no depth under any keypoint
    assert len(fa.uv) > 12 and (fa.depth == 0).all()
    assert match_pair(fa, sift_features(b.rgb, b.depth, 500), ds.intrinsics.K) is None
