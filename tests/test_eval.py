"""Evaluation: ATE, depth L1, mesh metrics with culling, result files and plots."""
import json

import numpy as np
import pytest
import torch
import trimesh

from plgslam.datasets import Intrinsics, SyntheticScene
from plgslam.datasets.base import quat_to_rot
from plgslam.eval import (ate, depth_l1_cm, frustum_mask, load_trajectory_tum, mesh_metrics, observed_mask,
                          plot_errors, plot_rgbd, plot_trajectory, point_metrics, save_mesh_ply, save_metrics_json,
                          save_trajectory_tum)


def _traj(n=60, seed=0):
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    s = np.linspace(0, 2 * np.pi, n)
    T[:, :3, 3] = np.stack([np.cos(s), np.sin(s), 0.3 * np.sin(2 * s)], 1)
    q = rng.normal(size=(n, 4))
    T[:, :3, :3] = quat_to_rot(q / np.linalg.norm(q, axis=1, keepdims=True))
    return T


def _rigid(seed=1, scale=1.0):
    q = np.random.default_rng(seed).normal(size=4)
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q / np.linalg.norm(q)) * scale
    T[:3, 3] = [1.0, -2.0, 0.5]
    return T


def test_ate_identity_is_zero():
    gt = _traj()
    for align in ("se3", "sim3", "none"):
        r = ate(gt, gt, align=align)
        assert r["rmse_cm"] < 1e-9 and r["max_cm"] < 1e-9 and r["errors_cm"].shape == (60,)
        assert set(r) >= {"rmse_cm", "mean_cm", "median_cm", "max_cm", "errors_cm", "transform", "scale"}


def test_ate_rigid_and_similarity_transforms_are_removed():
    gt = _traj()
    est = np.einsum("ij,njk->nik", np.linalg.inv(_rigid()), gt)  # est in another world frame
    assert ate(est, gt, align="none")["rmse_cm"] > 50
    r = ate(est, gt)
    assert r["rmse_cm"] < 1e-8 and np.allclose(r["transform"], _rigid()) and r["scale"] == 1.0
    S = _rigid(2, scale=0.5)
    est = gt.copy()
    est[:, :3, 3] = gt[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    assert ate(est, gt, align="se3")["rmse_cm"] > 10
    r = ate(est, gt, align="sim3")
    assert r["rmse_cm"] < 1e-8 and np.isclose(r["scale"], 2.0)


def test_ate_known_noise_gives_known_rmse():
    gt = _traj(200)
    d = np.random.default_rng(5).normal(size=(200, 3))
    est = gt.copy()
    est[:, :3, 3] += 0.02 * d / np.linalg.norm(d, axis=1, keepdims=True)  # every error exactly 2 cm
    r = ate(est, gt, align="none")
    assert np.isclose(r["rmse_cm"], 2.0) and np.isclose(r["mean_cm"], 2.0) and np.isclose(r["max_cm"], 2.0)
    r = ate(est, gt)  # alignment can only absorb a little of random noise
    assert 1.85 < r["rmse_cm"] <= 2.0
    est[3] = np.nan
    r = ate(est, gt, align="none")
    assert np.isnan(r["errors_cm"][3]) and r["n_valid"] == 199 and np.isclose(r["rmse_cm"], 2.0)
    with pytest.raises(ValueError):
        ate(gt[:5], gt)


def test_depth_l1():
    obs = np.full((4, 5), 2.0)
    obs[0] = 0
    obs[1, 0] = np.nan
    ren = obs + 0.03
    assert np.isclose(depth_l1_cm(ren, obs), 3.0)
    assert np.isclose(depth_l1_cm(torch.tensor(ren), torch.tensor(obs)), 3.0)
    assert np.isnan(depth_l1_cm(ren, np.zeros((4, 5))))



def _sampling_floor_cm(area, n):
    """Mean nearest-neighbour distance between two independent uniform samples of n points on
    a surface of this area (2D Poisson: 0.5 / sqrt(density)): the floor of the NICE-SLAM metric."""
    return 100 * 0.5 / np.sqrt(n / area)


def test_mesh_metrics_self_and_shifted():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    r = mesh_metrics(sphere, sphere, n_points=100000)
    floor = _sampling_floor_cm(sphere.area, 100000)  # 0.56 cm: the protocol's own noise
    assert r["accuracy_cm"] < 1.1 * floor and r["completion_cm"] < 1.1 * floor and r["completion_ratio_pct"] == 100
    plane = trimesh.creation.box(extents=(2.0, 2.0, 0.0001))
    up = plane.copy()
    up.apply_translation([0, 0, 0.03])  # 3 cm along the normal
    r = mesh_metrics(up, plane, n_points=50000)
    assert abs(r["accuracy_cm"] - 3.0) < 0.1 and abs(r["completion_cm"] - 3.0) < 0.1
    assert r["completion_ratio_pct"] == 100.0
    assert mesh_metrics(up, plane, n_points=20000, threshold=0.02)["completion_ratio_pct"] == 0.0
    big = sphere.copy()
    big.apply_scale(1.03)  # every point 3 cm off along its normal
    r = mesh_metrics(big, sphere, n_points=100000)
    assert abs(r["accuracy_cm"] - 3.0) < 0.15 and abs(r["completion_cm"] - 3.0) < 0.15


def test_mesh_metrics_on_synthetic_gt_with_culling():
    s = SyntheticScene(n_frames=100)
    gt = s.gt_mesh()
    poses, K = s.gt_poses(), s.intrinsics
    r = mesh_metrics(gt, gt, poses, K, n_points=100000)
    floor = _sampling_floor_cm(gt.area, 100000)  # ~2.2 cm for ~200 m2 of surface
    assert r["accuracy_cm"] < 1.1 * floor and r["completion_cm"] < 1.1 * floor and r["completion_ratio_pct"] > 85
    assert r["n_gt_points"] < 70000  # culling removed what the 100 frames never saw
    shifted = gt.copy()
    shifted.apply_translation([0, 0, 0.03])
    r2 = mesh_metrics(shifted, gt, poses, K, n_points=100000)
    # only floor, ceiling and box tops move off their GT planes (walls slide within theirs)
    assert r2["accuracy_cm"] > r["accuracy_cm"] + 0.2 and r2["completion_cm"] > r["completion_cm"] + 0.2


def test_frustum_mask():
    K = Intrinsics(100, 100, 49.5, 49.5, 100, 100)
    pts = np.array([[0, 0, 1.0], [0, 0, -1.0], [5, 0, 1.0], [0, 0, 20.0], [0.4, 0.4, 1.0]])
    m = frustum_mask(pts, np.eye(4)[None], K, depth_range=(0.1, 10))
    assert m.tolist() == [True, False, False, False, True]
    T = np.eye(4)
    T[:3, 3] = [5, 0, 0]
    assert frustum_mask(pts, np.stack([np.eye(4), T]), K).tolist()[2]


def test_observed_mask_leaves_out_occluded_and_unmeasured_points():
    K = Intrinsics(100, 100, 49.5, 49.5, 100, 100)
    depth = np.full((100, 100), 2.0)                  # a wall at z = 2 m
    depth[:, :10] = 0.0                                # no measurement in the left columns
    pts = np.array([[0, 0, 2.0], [0, 0, 1.0], [0, 0, 2.04], [0, 0, 2.2], [-0.95, 0, 1.0], [5, 0, 2.0]])
    # on the wall, in front of it (free space), within the tolerance behind it, occluded, no depth there, outside
    assert observed_mask(pts, np.eye(4)[None], K, [depth]).tolist() == [True, True, True, False, False, False]
    assert observed_mask(pts, np.eye(4)[None], K, [depth], tolerance=0.3).tolist()[3]
    T = np.eye(4)
    T[:3, 3] = [0, 0, 1.5]                             # a second camera behind the wall sees the occluded point
    assert observed_mask(pts, np.stack([np.eye(4), T]), K, [depth, np.full((100, 100), 1.0)]).tolist()[3]
    with pytest.raises(ValueError, match=r"depth map of shape \(50, 50\), expected \(100, 100\)"):
        observed_mask(pts, np.eye(4)[None], K, [np.ones((50, 50))])


def test_observed_culling_counts_only_what_the_frames_saw():
    s = SyntheticScene(layout="single_room", width=80, height=60, n_frames=40)
    gt, poses, K = s.gt_mesh(), s.gt_poses(), s.intrinsics
    depths = [s[i].depth for i in range(len(s))]
    frustum = mesh_metrics(gt, gt, poses, K, n_points=60000)
    observed = mesh_metrics(gt, gt, poses, K, n_points=60000, gt_depths=depths)
    assert observed["n_gt_points"] < frustum["n_gt_points"]         # occluded surface left out
    assert observed["n_est_points"] == frustum["n_est_points"]       # the estimate: frustum culling alone
    assert observed["accuracy_cm"] == frustum["accuracy_cm"]     # measured against the frustum-culled GT
    assert observed["completion_ratio_pct"] >= frustum["completion_ratio_pct"]
    # a reconstruction of exactly what the frames saw: their back-projected depth
    seen = []
    for i in range(len(s)):
        z = depths[i]
        v, u = np.mgrid[0:K.height, 0:K.width]
        pc = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], -1)[z > 0]
        seen.append(pc @ poses[i][:3, :3].T + poses[i][:3, 3])
    est = trimesh.PointCloud(np.concatenate(seen))
    p_gt = trimesh.sample.sample_surface(gt, 60000, seed=1)[0]
    in_view = p_gt[frustum_mask(p_gt, poses, K)]
    full = point_metrics(est.vertices, in_view)
    obs = point_metrics(est.vertices, in_view, p_gt_completion=p_gt[observed_mask(p_gt, poses, K, depths)])
    assert obs["accuracy_cm"] == full["accuracy_cm"]
    # measured: 85.6 % of the frustum-culled GT against 99.7 % of the observed GT
    assert obs["completion_ratio_pct"] > 99 and obs["completion_ratio_pct"] > full["completion_ratio_pct"] + 10


def test_run_metrics_score_the_mesh_under_both_cullings():
    from plgslam.runner import evaluate
    from plgslam.slam import SLAMResult
    s = SyntheticScene(layout="single_room", width=80, height=60, n_frames=30)
    gt = s.gt_poses()
    res = SLAMResult(np.arange(30.0), gt, s.gt_mesh(), {}, [], gt)     # a perfect run: the GT mesh itself
    m = evaluate(res, s, mesh_points=50000)
    assert m["ate"]["rmse_cm"] < 1e-6
    assert m["mesh_observed"]["accuracy_cm"] == m["mesh"]["accuracy_cm"]
    # two independent samplings of one mesh: measured 98.4 % within 5 cm (the sampling floor at 50k points)
    assert m["mesh_observed"]["completion_ratio_pct"] > 97 and m["mesh"]["completion_ratio_pct"] > 97
    full = s.gt_mesh()
    res.mesh = trimesh.Trimesh(full.vertices, full.faces[full.triangles_center[:, 2] > 1.0])   # only above 1 m
    m = evaluate(res, s, mesh_points=50000)
    assert m["mesh_observed"]["accuracy_cm"] == m["mesh"]["accuracy_cm"]
    # both miss what lies below 1 m: measured 67.2 % (frustum) and 66.6 % (observed GT)
    assert 50 < m["mesh"]["completion_ratio_pct"] < 80 and 50 < m["mesh_observed"]["completion_ratio_pct"] < 80


def test_io_roundtrips(tmp_path):
    gt = _traj(10)
    ts = 1341841873.405959 + np.arange(10) / 30
    save_trajectory_tum(tmp_path / "t" / "traj.txt", ts, gt)
    t2, p2 = load_trajectory_tum(tmp_path / "t" / "traj.txt")
    assert np.allclose(t2, ts, atol=1e-6) and np.allclose(p2, gt, atol=1e-6)
    save_metrics_json(tmp_path / "m.json", {"a": np.float32(1.5), "b": np.arange(3), "c": np.nan,
                                            "d": {"e": np.int64(2), "f": True}, "g": torch.tensor([1.0])})
    d = json.loads((tmp_path / "m.json").read_text())
    assert d == {"a": 1.5, "b": [0, 1, 2], "c": None, "d": {"e": 2, "f": True}, "g": [1.0]}
    mesh = trimesh.creation.box()
    save_mesh_ply(tmp_path / "mesh.ply", mesh)
    back = trimesh.load(tmp_path / "mesh.ply")
    assert np.allclose(back.area, mesh.area)


def test_plots(tmp_path):
    gt = _traj(50)
    est = gt.copy()
    est[:, :3, 3] += 0.01
    err = ate(est, gt)["errors_cm"]
    plot_trajectory(tmp_path / "traj.png", est, gt, err)
    plot_trajectory(tmp_path / "gt.png", None, gt)
    plot_errors(tmp_path / "err.png", np.arange(50) / 30, err)
    plot_rgbd(tmp_path / "rgbd.png", np.zeros((8, 8, 3), np.uint8), np.ones((8, 8)))
    for n in ("traj", "gt", "err", "rgbd"):
        assert (tmp_path / f"{n}.png").read_bytes()[:4] == b"\x89PNG"
