"""Synthetic scene: exact depth (vs. an independent mesh ray cast), motion, texture, speed."""
import time

import numpy as np
import pytest

from plgslam.datasets import Intrinsics, SyntheticScene, open_dataset


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene()


def _ray_mesh(origin, dirs, tris):
    """Nearest hit t per ray (Moller-Trumbore, float64) against triangles (F, 3, 3); inf = miss."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    best = np.full(len(dirs), np.inf)
    for s in range(0, len(dirs), 256):
        d = dirs[s:s + 256, None]  # (R, 1, 3)
        p = np.cross(d, e2[None])
        det = (p * e1[None]).sum(-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        tv = origin - v0
        u = (p * tv[None]).sum(-1) * inv
        q = np.cross(tv, e1)[None]
        v = (q * d).sum(-1) * inv
        t = (q * e2[None]).sum(-1) * inv
        hit = ok & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 1e-9)
        best[s:s + 256] = np.where(hit, t, np.inf).min(1)
    return best


def test_basic_properties(scene):
    assert scene.name == "synthetic" and len(scene) == 100 and scene.has_gt
    K = scene.intrinsics
    assert (K.width, K.height) == (160, 120) and K.fx == K.fy == 120.0
    f = scene[0]
    assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.pose.shape == (4, 4) and f.pose.dtype == np.float64
    lo, hi = scene.scene_bounds()
    assert (f.depth > 0.1).all() and f.depth.max() < np.linalg.norm(hi - lo)  # closed building
    assert np.allclose(np.linalg.det(scene.gt_poses()[:, :3, :3]), 1)
    assert 6.0 < hi[0] < 7.2 and 6.0 < hi[1] < 7.2 and hi[2] == 2.5


def test_depth_matches_ray_cast_of_gt_mesh(scene):
    mesh = scene.gt_mesh()
    tris = np.asarray(mesh.triangles)
    K = scene.intrinsics
    u, v = np.meshgrid(np.arange(1, K.width, 4), np.arange(1, K.height, 4))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    for i in (0, 40, 99):
        T = scene.gt_poses()[i]
        t_mesh = _ray_mesh(T[:3, 3], rays @ T[:3, :3].T, tris)
        depth = scene[i].depth[v.ravel(), u.ravel()]
        err = np.abs(t_mesh - depth)  # ray z = 1 in camera space, so t is z-depth
        assert np.isfinite(t_mesh).all()
        assert np.mean(err < 1e-4) > 0.99 and np.median(err) < 1e-5, (i, np.sort(err)[-5:])


def test_gt_mesh_is_visible_surface_with_outward_normals(scene):
    mesh = scene.gt_mesh()
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    c = mesh.triangles_center + 0.01 * mesh.face_normals  # just off the surface, on its free side
    lo, hi = scene.scene_bounds()
    inside_box = ((c[:, None] > scene.box_lo[None]) & (c[:, None] < scene.box_hi[None])).all(2).any(1)
    assert ((c > lo) & (c < hi)).all(1).all() and not inside_box.any()
    c = mesh.triangles_center - 0.01 * mesh.face_normals  # behind: solid or outside
    behind = ((c[:, None] > scene.box_lo[None]) & (c[:, None] < scene.box_hi[None])).all(2).any(1)
    assert (behind | ~((c > lo) & (c < hi)).all(1)).all()


def test_motion_is_smooth_and_realistic(scene):
    P = scene.gt_poses()
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert 0.01 < step.min() and step.max() < 0.03
    R = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 2.0
    acc = np.linalg.norm(np.diff(P[:, :3, 3], 2, axis=0), axis=1)
    assert acc.max() < 0.003  # no jumps
    x0 = scene.room_x[0]
    assert P[0, 0, 3] < x0 - 0.5 < x0 + 0.5 < P[-1, 0, 3]  # room A -> through the door -> room B


def test_full_tour_visits_all_rooms_and_returns():
    s = SyntheticScene(n_frames=440)
    P = s.gt_poses()
    assert 350 < s.frames_per_tour < 600
    rooms = set(s.room_of(P[:, :3, 3]).tolist())
    assert rooms == {0, 1, 2, 3}
    k = int(round(s.frames_per_tour))
    assert np.linalg.norm(P[k, :3, 3] - P[0, :3, 3]) < 0.05
    # camera keeps >= 0.3 m from every solid box
    c = P[:, :3, 3]
    gap = np.maximum(np.maximum(s.box_lo[None] - c[:, None], c[:, None] - s.box_hi[None]), 0)
    assert np.linalg.norm(gap, axis=2).min() > 0.3
    fit = SyntheticScene(n_frames=50, speed=None)
    assert np.isclose(fit.speed * 50, fit.tour_length)


def test_colour_is_textured_and_view_consistent(scene):
    """Back-project frame i with its depth and pose, project into frame j: colours agree."""
    K = scene.intrinsics
    a, b = scene[10], scene[16]
    assert a.rgb.std() > 20 and np.abs(np.diff(a.rgb.astype(float), axis=1)).mean() > 2
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    pc = np.stack([(u - K.cx) / K.fx * a.depth, (v - K.cy) / K.fy * a.depth, a.depth], -1).reshape(-1, 3)
    pw = pc @ a.pose[:3, :3].T + a.pose[:3, 3]
    pb = (pw - b.pose[:3, 3]) @ b.pose[:3, :3]
    ub = np.round(K.fx * pb[:, 0] / pb[:, 2] + K.cx).astype(int)
    vb = np.round(K.fy * pb[:, 1] / pb[:, 2] + K.cy).astype(int)
    ok = (pb[:, 2] > 0) & (ub >= 0) & (ub < K.width) & (vb >= 0) & (vb < K.height)
    vis = ok.copy()
    vis[ok] = np.abs(b.depth[vb[ok], ub[ok]] - pb[ok, 2]) < 0.02  # not occluded
    assert vis.mean() > 0.5
    diff = np.abs(a.rgb.reshape(-1, 3)[vis].astype(float) - b.rgb[vb[vis], ub[vis]].astype(float))
    assert np.median(diff) < 6, np.median(diff)


def test_options_noise_and_determinism():
    s = SyntheticScene(seed=3, n_frames=10, depth_noise=0.01, resize=0.5, crop_edge=4, max_depth=3.0)
    assert s.intrinsics == Intrinsics(120, 120, 79.5, 59.5, 160, 120).scaled(0.5).cropped(4)
    f = s[2]
    assert f.rgb.shape == (52, 72, 3) and f.depth.max() <= 3.0
    exact = SyntheticScene(seed=3, n_frames=10)[2].depth
    noisy = SyntheticScene(seed=3, n_frames=10, depth_noise=0.01)[2].depth
    assert 0.008 < np.std(noisy - exact) < 0.012
    assert np.array_equal(noisy, SyntheticScene(seed=3, n_frames=10, depth_noise=0.01)[2].depth)
    other = SyntheticScene(seed=4, n_frames=10)
    assert not np.array_equal(other[0].rgb, SyntheticScene(seed=3, n_frames=10)[0].rgb)


def test_render_speed():
    s = open_dataset("demo")
    t = time.perf_counter()
    for f in s:
        pass
    dt = time.perf_counter() - t
    t = time.perf_counter()
    s[50]
    cached = time.perf_counter() - t
    print(f"\nsynthetic render: {len(s)} frames {s.intrinsics.width}x{s.intrinsics.height} in {dt:.2f} s "
          f"({1000 * dt / len(s):.1f} ms/frame; cached read {1000 * cached:.2f} ms)")


# ---- the single-room layout (issue #6) and the long tour (issue #8) ----------------------------

@pytest.fixture(scope="module")
def room():
    return SyntheticScene(layout="single_room", n_frames=100)


def test_single_room_is_one_closed_room(room):
    lo, hi = room.scene_bounds()
    assert room.layout == "single_room" and len(room) == 100 and room.has_gt
    assert 4.2 <= hi[0] <= 4.8 and 4.2 <= hi[1] <= 4.8 and hi[2] == 2.5
    assert len(room.box_lo) == 7 and (room.box_kind == 3).all()                 # 7 furniture boxes, no inner walls
    for i in (0, 50, 99):
        assert (room[i].depth > 0.1).all() and room[i].depth.max() < np.linalg.norm(hi - lo)   # closed
    # the furniture boxes stand inside the room and apart from each other
    assert ((room.box_lo >= lo - 1e-9) & (room.box_hi <= hi + 1e-9)).all()
    for a in range(len(room.box_lo)):
        for b in range(a + 1, len(room.box_lo)):
            overlap = np.minimum(room.box_hi[a], room.box_hi[b]) - np.maximum(room.box_lo[a], room.box_lo[b])
            on_top = overlap[2] == 0 and (overlap[:2] > 0).all()           # the box on the table
            assert (overlap <= 0).any() or on_top, (a, b)
    assert not np.array_equal(room[0].rgb, SyntheticScene(n_frames=1)[0].rgb)
    with pytest.raises(ValueError, match="layout"):
        SyntheticScene(layout="three_rooms")


def test_single_room_path_stays_in_the_room_and_looks_around(room):
    P = room.gt_poses()
    c = P[:, :3, 3]
    lo, hi = room.scene_bounds()
    assert (c[:, :2] > lo[:2] + 1.2).all() and (c[:, :2] < hi[:2] - 1.2).all()   # >= 1.2 m from every wall
    gap = np.maximum(np.maximum(room.box_lo[None] - c[:, None], c[:, None] - room.box_hi[None]), 0)
    assert np.linalg.norm(gap, axis=2).min() > 0.4                              # and from the furniture
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert 0.02 < step.min() and step.max() < 0.03
    R = np.einsum("nji,njk->nik", P[:-1, :3, :3], P[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert ang.max() < 2.5                                                      # measured 1.9 (seed 0)
    assert np.linalg.norm(np.diff(c, 2, axis=0), axis=1).max() < 0.003
    fwd = P[:, :3, 2]
    yaw = np.degrees(np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0])))
    assert yaw.max() - yaw.min() > 120                                          # measured 154 deg in 100 frames
    loop = SyntheticScene(layout="single_room", n_frames=400)
    k = round(loop.frames_per_tour)
    assert 200 < k < 300 and np.linalg.norm(loop.gt_poses()[k, :3, 3] - c[0]) < 0.05   # a closed loop


def test_single_room_depth_matches_ray_cast_of_gt_mesh(room):
    tris = np.asarray(room.gt_mesh().triangles)
    K = room.intrinsics
    u, v = np.meshgrid(np.arange(1, K.width, 4), np.arange(1, K.height, 4))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    hit_furniture = 0.0
    for i in (0, 30, 60, 99):
        T = room.gt_poses()[i]
        t_mesh = _ray_mesh(T[:3, 3], rays @ T[:3, :3].T, tris)
        err = np.abs(t_mesh - room[i].depth[v.ravel(), u.ravel()])
        assert np.isfinite(t_mesh).all()
        assert np.mean(err < 1e-4) > 0.99 and np.median(err) < 1e-5, (i, np.sort(err)[-5:])
        hit_furniture += (room.cast(T[:3, 3], rays @ T[:3, :3].T)[3] >= 0).mean() / 4
    assert hit_furniture > 0.05                                                 # it sees furniture, not only walls


def test_single_room_gt_mesh_faces_free_space(room):
    mesh = room.gt_mesh()
    lo, hi = room.scene_bounds()
    solid = lambda c: ((c[:, None] > room.box_lo[None]) & (c[:, None] < room.box_hi[None])).all(2).any(1)
    front = mesh.triangles_center + 0.01 * mesh.face_normals
    assert ((front > lo) & (front < hi)).all(1).all() and not solid(front).any()
    back = mesh.triangles_center - 0.01 * mesh.face_normals
    assert (solid(back) | ~((back > lo) & (back < hi)).all(1)).all()


def test_long_tour_leaves_and_reenters_every_room():
    """issue #8's long sequence: the default tour at 1500 frames goes round about three times."""
    s = SyntheticScene(n_frames=1500)
    rooms = s.room_of(s.gt_poses()[:, :3, 3])
    entered = rooms[1:][rooms[1:] != rooms[:-1]]                 # the room of each frame after a door
    counts = np.bincount(entered, minlength=4)
    assert set(rooms.tolist()) == {0, 1, 2, 3}
    # measured (seeds 0-2): 13-14 door crossings, each room entered 3-4 times, 316-457 frames in each
    assert len(entered) >= 12 and (counts >= 3).all() and (np.bincount(rooms, minlength=4) > 250).all(), counts


@pytest.mark.parametrize("layout, columns", [("six_rooms", 3), ("eight_rooms", 4)])
def test_wider_layouts_tour_every_room_with_clear_furniture(layout, columns):
    """Two rows of 3 or 4 rooms: the tour goes through every room and back to its start, keeps
    clear of the furniture, and no piece of furniture cuts into a wall or into another piece."""
    s = SyntheticScene(layout=layout, n_frames=1000)
    lo, hi = s.scene_bounds()
    assert 3.0 * columns <= hi[0] <= 3.6 * columns and 6.0 <= hi[1] <= 7.2
    P = s.gt_poses()
    c = P[:, :3, 3]
    k = int(round(s.frames_per_tour))
    assert 230 * columns < k < 260 * columns                          # measured: seeds 0-2, 694-990
    assert set(s.room_of(c[:k]).tolist()) == set(range(2 * columns))
    loop = SyntheticScene(layout=layout, n_frames=k + 1).gt_poses()
    assert np.linalg.norm(loop[k, :3, 3] - loop[0, :3, 3]) < 0.05
    gap = np.maximum(np.maximum(s.box_lo[None] - c[:, None], c[:, None] - s.box_hi[None]), 0)
    assert np.linalg.norm(gap, axis=2).min() > 0.3
    step = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert 0.01 < step.min() and step.max() < 0.03
    furniture = np.flatnonzero(s.box_kind == 3)
    overlap = ((s.box_lo[furniture, None] < s.box_hi[None] - 1e-9) & (s.box_lo[None] < s.box_hi[furniture, None] - 1e-9)).all(2)
    overlap[np.arange(len(furniture)), furniture] = False              # a box with itself
    assert not overlap.any()


def test_eight_rooms_depth_matches_ray_cast_of_gt_mesh():
    s = SyntheticScene(layout="eight_rooms", n_frames=1000, width=40, height=30)
    tris = np.asarray(s.gt_mesh().triangles)
    K = s.intrinsics
    u, v = np.meshgrid(np.arange(1, K.width, 3), np.arange(1, K.height, 3))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    for i in (150, 700):                                             # rooms 1 and 5: middle ones, of each row
        T = s.gt_poses()[i]
        t_mesh = _ray_mesh(T[:3, 3], rays @ T[:3, :3].T, tris)
        err = np.abs(t_mesh - s[i].depth[v.ravel(), u.ravel()])
        assert np.isfinite(t_mesh).all() and np.mean(err < 1e-4) > 0.99, (i, np.sort(err)[-5:])
