"""The surfel model the odometry takes its keyframe depth from: fusion, free space, bounds."""
import pytest
import torch
from _common import DEVICES, seeded

from plgslam.geometry import invert
from plgslam.odometry import update, vertex_map
from plgslam.surfels import SurfelModel

H, W = 48, 64


def intrinsics(device):
    return torch.tensor([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]], device=device)


def plane(K, dist, n=(0.2, -0.1, -1.0)):
    """Depth (H, W) of the plane n . x = -dist seen from the origin."""
    n = torch.nn.functional.normalize(torch.tensor(n, device=K.device), dim=0)
    return -dist / (vertex_map(torch.ones(H, W, device=K.device), K) @ n)


@pytest.mark.parametrize("device", DEVICES)
def test_a_fused_frame_renders_as_itself(device):
    K = intrinsics(device)
    depth = plane(K, 1.5)
    grey = torch.rand(H, W, generator=seeded(0)).to(device)
    model = SurfelModel(K, H, W)
    model.fuse(depth, grey, torch.eye(4, device=device))
    assert len(model) == H * W
    d, i = model.render(torch.eye(4, device=device))
    inner = (slice(2, -2), slice(2, -2))
    # each pixel is the weighted mean of its 2x2 splats on a smooth plane: measured worst case 0.4 %
    torch.testing.assert_close(d[inner], depth[inner], rtol=1e-2, atol=0)
    assert (i[inner] >= 0).all() and (i[inner] <= 1).all()


@pytest.mark.parametrize("device", DEVICES)
def test_fusion_averages_the_noise_and_keeps_the_pose(device):
    """Ten noisy views of a plane from slightly moved cameras: the model's depth is closer to
    the truth than one frame's, and no surfel is added for a pixel that matched."""
    K, g = intrinsics(device), seeded(1)
    truth = plane(K, 2.0)
    model = SurfelModel(K, H, W)
    for k in range(10):
        T = update(torch.eye(4, dtype=torch.float64), torch.tensor([0, 0, 0, 0.002 * k, 0, 0],
                                                                       dtype=torch.float64)).float().to(device)
        X = vertex_map(truth, K).reshape(-1, 3)             # the plane's points in camera 0
        pc = X - T[:3, 3]                                   # seen from camera k (pure translation)
        u = torch.round(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).long()
        v = torch.round(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).long()
        depth = torch.zeros(H * W, device=device)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        depth[(v * W + u)[ok]] = pc[ok, 2]
        depth = depth.view(H, W) * (1 + 0.005 * torch.randn(H, W, generator=g).to(device))
        model.fuse(depth, torch.full((H, W), 0.5, device=device), T)
    assert len(model) < 2 * H * W
    d, _ = model.render(torch.eye(4, device=device))
    inner = (slice(4, -4), slice(4, -4))
    err = (d[inner] - truth[inner]).abs().mean() / truth[inner].mean()
    assert float(err) < 0.0025                               # one frame's noise: 0.5 % (0.4 % mean abs)


@pytest.mark.parametrize("device", DEVICES)
def test_surfels_seen_in_free_space_fade_and_far_depth_is_not_fused(device):
    K = intrinsics(device)
    model = SurfelModel(K, H, W, max_depth=3.0)
    I, grey = torch.eye(4, device=device), torch.full((H, W), 0.5, device=device)
    model.fuse(plane(K, 1.0), grey, I)                        # a wall at 1 m, then it is gone
    far = plane(K, 2.0)
    for _ in range(3):
        model.fuse(far, grey, I)
    d, _ = model.render(I)
    inner = (slice(2, -2), slice(2, -2))
    torch.testing.assert_close(d[inner], far[inner], rtol=1e-2, atol=0)
    beyond = SurfelModel(K, H, W, max_depth=3.0)
    beyond.fuse(plane(K, 3.5), grey, I)
    assert len(beyond) == 0 and not beyond.render(I)[0].any()


def test_the_model_is_bounded_and_keeps_what_it_saw_last():
    K = intrinsics("cpu")
    model = SurfelModel(K, H, W, capacity=2 * H * W)
    grey = torch.full((H, W), 0.5)
    for k in range(6):                                        # a new wall each frame: nothing matches
        T = torch.eye(4)
        T[0, 3] = 10.0 * k
        model.fuse(plane(K, 1.0), grey, T)
        assert len(model) <= 2 * H * W
    assert int(model.seen.min()) >= 4                         # the two latest walls remain
    last = torch.eye(4)
    last[0, 3] = 50.0
    assert model.render(last)[0].any() and not model.render(torch.eye(4))[0].any()


def test_state_dict_round_trip():
    K = intrinsics("cpu")
    model = SurfelModel(K, H, W)
    model.fuse(plane(K, 1.2), torch.rand(H, W, generator=seeded(2)), torch.eye(4))
    copy = SurfelModel(K, H, W)
    copy.load_state_dict(model.state_dict())
    T = invert(update(torch.eye(4, dtype=torch.float64), torch.tensor([0.01, 0, 0, 0.02, 0, 0],
                                                                        dtype=torch.float64))).float()
    for a, b in zip(model.render(T), copy.render(T)):
        assert torch.equal(a, b)
    assert copy.frames == model.frames == 1
