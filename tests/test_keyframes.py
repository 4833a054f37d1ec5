"""The keyframe database: compact storage, depth round trip, pixel sampling, overlap, backprojection."""
import numpy as np
import pytest
import torch

from plgslam.datasets import SyntheticScene
from plgslam.geometry import invert, transform
from plgslam.keyframes import KeyframeDatabase, _decode_depth, _encode_depth, backproject

from _common import seeded

H, W = 30, 40


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene(width=W, height=H, n_frames=8)


def _db(scene, n=2):
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32)
    db = KeyframeDatabase(K, H, W, "cpu")
    for i in range(n):
        f = scene[2 * i]
        db.add(2 * i, torch.from_numpy(f.rgb), torch.from_numpy(f.depth),
               torch.from_numpy(f.pose), submap=i % 2)
    return db


def test_compact_storage(scene):
    db = _db(scene, 3)
    assert len(db) == 3 and db.poses.shape == (3, 4, 4) and db.poses.dtype == torch.float32
    for k in db.frames:
        assert k.rgb.dtype == torch.uint8 and k.rgb.shape == (H, W, 3)
        assert k.depth_mm.element_size() == 2 and k.depth_mm.shape == (H, W)
        assert k.nbytes == 5 * H * W + 64
    assert db.nbytes == 3 * (5 * H * W + 64)
    assert [k.submap for k in db.frames] == [0, 1, 0]
    torch.testing.assert_close(db.poses[1], torch.from_numpy(scene[2].pose).float())


def test_stored_pose_is_a_copy(scene):
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32)
    db = KeyframeDatabase(K, H, W, "cpu")
    T = torch.eye(4, requires_grad=True)
    db.add(0, torch.zeros(H, W, 3, dtype=torch.uint8), torch.ones(H, W), T * 1)
    assert not db.poses.requires_grad


def test_depth_round_trip_within_half_a_millimetre():
    g = seeded(0)
    d = torch.cat([torch.rand(10000, generator=g) * 65.5, torch.tensor([0.0, 0.0005, 32.767, 32.768, 40.0,
                                                                         65.535])])
    back = _decode_depth(_encode_depth(d))
    assert _encode_depth(d).dtype == torch.int16
    assert (back - d).abs().max() <= 0.5e-3 + 1e-5          # + float32 resolution at 65 m
    assert back[-1].item() == pytest.approx(65.535, abs=1e-5)      # uint16 range, beyond int16
    # missing depth stays missing; negatives map to missing
    assert _decode_depth(_encode_depth(torch.tensor([0.0, -1.0]))).eq(0).all()


def test_image_round_trip(scene):
    db = _db(scene, 1)
    f = scene[0]
    rgb, depth = db.image(0)
    assert rgb.dtype == torch.float32 and rgb.shape == (H, W, 3)
    np.testing.assert_allclose(rgb.numpy(), f.rgb / 255.0, atol=1e-6)
    assert (depth - torch.from_numpy(f.depth)).abs().max() <= 0.5e-3 + 1e-5


def test_sample_shapes_and_values(scene):
    db = _db(scene, 3)
    which, uv, rgb, depth = db.sample([0, 2], 101, seeded(1), border=4)
    assert which.shape == (101,) and uv.shape == (101, 2) and rgb.shape == (101, 3) and depth.shape == (101,)
    assert which.dtype == torch.long and set(which.tolist()) == {0, 1}
    assert abs(int((which == 0).sum()) - int((which == 1).sum())) <= 1              # spread evenly
    assert (uv[:, 0] >= 4).all() and (uv[:, 0] < W - 4).all() and (uv[:, 1] >= 4).all() and (uv[:, 1] < H - 4).all()
    for j, kf in enumerate([0, 2]):
        img, dep = db.image(kf)
        m = which == j
        x, y = uv[m, 0].long(), uv[m, 1].long()
        torch.testing.assert_close(rgb[m], img[y, x])
        torch.testing.assert_close(depth[m], dep[y, x])


def test_sample_fewer_pixels_than_keyframes(scene):
    db = _db(scene, 3)
    which, uv, rgb, depth = db.sample([0, 1, 2], 2, seeded(2))
    assert which.tolist() == [0, 1] and uv.shape == (2, 2)


def _interior_depth(depth, border=1):
    d = torch.zeros_like(depth)
    d[border:-border, border:-border] = depth[border:-border, border:-border]
    return d


def test_overlap_own_points_and_points_behind(scene):
    db = _db(scene, 2)
    _, depth = db.image(0)
    pts = backproject(_interior_depth(depth), db.K, db.poses[0], 300, seeded(3))
    assert pts.shape == (300, 3)
    ov = db.overlap(pts, [0])
    assert ov.shape == (1,) and ov.item() == pytest.approx(1.0)
    # the same points mirrored behind the camera of keyframe 0
    T = db.poses[0]
    pc = transform(invert(T), pts)
    behind = transform(T, pc * torch.tensor([1.0, 1.0, -1.0]))
    assert db.overlap(behind, [0]).item() == 0.0
    assert db.overlap(pts).shape == (2,)
    assert db.overlap(pts, []).numel() == 0


def test_overlap_is_one_for_all_own_points_including_the_border(scene):
    db = _db(scene, 1)
    _, depth = db.image(0)
    pts = backproject(depth, db.K, db.poses[0], 300, seeded(3))
    assert db.overlap(pts, [0]).item() == 1.0


def test_overlap_partial(scene):
    db = _db(scene, 1)
    _, depth = db.image(0)
    T = db.poses[0]
    pts = backproject(_interior_depth(depth), db.K, T, 200, seeded(4))
    pc = transform(invert(T), pts)
    far_left = transform(T, pc + torch.tensor([-100.0, 0.0, 0.0]))       # way out of the frustum
    assert db.overlap(torch.cat([pts, far_left]), [0]).item() == pytest.approx(0.5)


def test_backproject_lands_on_observed_depth(scene):
    f = scene[0]
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32)
    T = torch.from_numpy(f.pose).float()
    depth = torch.from_numpy(f.depth)
    pts = backproject(depth, K, T, 100, seeded(5))
    pc = transform(invert(T), pts)
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    torch.testing.assert_close(u, torch.round(u), atol=1e-3, rtol=0)
    torch.testing.assert_close(v, torch.round(v), atol=1e-3, rtol=0)
    torch.testing.assert_close(pc[:, 2], depth[torch.round(v).long(), torch.round(u).long()], atol=1e-4, rtol=0)
    # no valid depth: no points; fewer valid pixels than asked: capped
    assert backproject(torch.zeros(H, W), K, T, 10, seeded(6)).shape == (0, 3)
    d1 = torch.zeros(H, W)
    d1[3, 4] = 2.0
    assert backproject(d1, K, T, 10, seeded(7)).shape == (1, 3)
