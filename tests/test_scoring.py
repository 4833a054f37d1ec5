"""Scores of a run: RPE, the pose alignment, far nearest-neighbour distances, GT mesh discovery,
and ``plgslam eval`` on a Replica-layout scene written here."""
import json

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from plgslam import eval as ev
from plgslam import scoring
from plgslam.cli import main
from plgslam.datasets import SyntheticScene


def _rigid(rotvec, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec(rotvec).as_matrix(), t
    return T


def _path(n=20):
    rng = np.random.default_rng(0)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, 3] = np.cumsum(rng.normal(0, 0.03, (n, 3)), 0)
    P[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.02, (n, 3)), 0)).as_matrix()
    return P


def test_rpe_ignores_the_world_frame_and_finds_one_bad_motion():
    gt = _path()
    W = _rigid([0.1, -0.4, 0.3], [1.0, 2.0, -0.5])
    assert ev.rpe(W @ gt, gt)["trans_rmse_cm"] < 1e-9
    est = gt.copy()
    est[10:, 0, 3] += 0.02                       # one 2 cm jump between frames 9 and 10
    r = ev.rpe(est, gt)
    assert r["pairs"] == 19 and abs(r["trans_rmse_cm"] - 2.0 / np.sqrt(19)) < 1e-9 and r["rot_rmse_deg"] < 1e-6
    est = gt.copy()
    est[10:] = _rigid([0, 0, np.radians(3.0)], [0, 0, 0]) @ est[10:]    # the rest turned 3 degrees at frame 10
    assert abs(ev.rpe(est, gt)["rot_mean_deg"] - 3.0 / 19) < 1e-9


def test_rpe_rejects_mismatched_or_empty_input():
    with pytest.raises(ValueError, match="both be"):
        ev.rpe(_path(5), _path(6))
    with pytest.raises(ValueError, match="no pair"):
        ev.rpe(np.full((3, 4, 4), np.nan), _path(3))


def test_pose_alignment_is_well_posed_on_a_straight_path():
    gt = np.tile(np.eye(4), (10, 1, 1))
    gt[:, 0, 3] = np.linspace(0, 0.3, 10)        # straight: positions alone leave the roll free
    W = _rigid([0.3, 1.2, -0.7], [0.5, -1.0, 2.0])
    A = scoring.pose_alignment(np.linalg.inv(W) @ gt, gt)
    np.testing.assert_allclose(A, W, atol=1e-9)


def test_nearest_distances_exact_near_and_bounded_far():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, (20000, 3)) * [2, 2, 0.01]              # a thin slab
    q = np.concatenate([rng.uniform(0, 1, (500, 3)) * [2, 2, 0.1],
                        rng.uniform(0, 1, (500, 3)) * [2, 2, 1.0] + [0, 0, 0.2]])
    exact = cKDTree(pts).query(q)[0]
    d = ev.nearest_distances(pts, q)
    near = exact <= 0.1
    assert near.sum() > 400 and np.array_equal(d[near], exact[near])
    over = d[~near] - exact[~near]
    assert (over >= -1e-12).all() and over.max() <= 0.05 * np.sqrt(3) and over.max() > 0


def test_find_gt_mesh_knows_replica_and_scannet_layouts(tmp_path):
    (tmp_path / "room0").mkdir()
    assert scoring.find_gt_mesh(tmp_path / "room0") is None and scoring.find_gt_mesh(None) is None
    (tmp_path / "room0_mesh.ply").write_bytes(b"x")
    assert scoring.find_gt_mesh(tmp_path / "room0") == tmp_path / "room0_mesh.ply"
    scan = tmp_path / "scene0000_00"
    scan.mkdir()
    (scan / "scene0000_00_vh_clean_2.ply").write_bytes(b"x")
    assert scoring.find_gt_mesh(scan) == scan / "scene0000_00_vh_clean_2.ply"


def _replica_scene(root, scene, n):
    """A Replica (NICE-SLAM layout) folder of ``n`` frames of ``scene``, its mesh beside it."""
    res = root / "room0" / "results"
    res.mkdir(parents=True)
    for i in range(n):
        f = scene[i]
        cv2.imwrite(str(res / f"frame{i:06d}.jpg"), f.rgb[:, :, ::-1])
        cv2.imwrite(str(res / f"depth{i:06d}.png"), np.round(f.depth * 6553.5).astype(np.uint16))
    np.savetxt(root / "room0" / "traj.txt", scene.gt_poses()[:n].reshape(n, 16))
    K = scene.intrinsics
    (root / "room0" / "cam_params.json").write_text(json.dumps(
        {"camera": {"w": K.width, "h": K.height, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "scale": 6553.5}}))
    ev.save_mesh_ply(root / "room0_mesh.ply", scene.gt_mesh())
    return root / "room0"


def test_eval_scores_a_replica_run_against_the_mesh_beside_it(tmp_path, capsys):
    scene = SyntheticScene(layout="single_room", width=64, height=48, n_frames=8)
    data = _replica_scene(tmp_path, scene, 8)
    run = tmp_path / "run"
    run.mkdir()
    W = _rigid([0.2, -0.1, 0.5], [0.3, 0.4, -0.2])              # the run's own world frame
    gt = scene.gt_poses()
    ev.save_trajectory_tum(run / "trajectory.txt", np.arange(8.0), np.linalg.inv(W) @ gt)
    est = scene.gt_mesh()
    est.apply_transform(np.linalg.inv(W))
    ev.save_mesh_ply(run / "mesh.ply", est)
    (run / "run.json").write_text(json.dumps({"data": str(data), "dataset_options": {}, "max_frames": None}))
    assert main(["eval", str(run), "--points", "100000", "--quiet"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert json.loads(capsys.readouterr().out) == m
    assert m["gt_mesh"] == str(tmp_path / "room0_mesh.ply") and m["mesh_points"] == 100000
    assert m["ate"]["rmse_cm"] < 1e-4 and m["rpe"]["trans_rmse_cm"] < 1e-4
    # the GT mesh against itself: two samplings of 100k points on ~100 m^2 (floor 0.5 / sqrt(n / area));
    # unaligned it would be tens of cm
    assert m["mesh"]["accuracy_cm"] < 2.5 and m["mesh"]["completion_ratio_pct"] > 95
    np.testing.assert_allclose(np.loadtxt(run / "alignment.txt"), W, atol=1e-5)
    moved = scoring.load_mesh(run / "mesh_gt_frame.ply")
    np.testing.assert_allclose(moved.vertices, scene.gt_mesh().vertices, atol=1e-4)
    assert "depth_l1" not in m                    # no checkpoint in this run folder


@pytest.mark.parametrize("extra, message", [([], "trajectory.txt not found"), (["--points", "10"], "--points must be"),
                                            (["--gt-traj", "nope.txt"], "GT trajectory nope.txt does not exist")])
def test_eval_reports_bad_input_in_one_line(tmp_path, capsys, extra, message):
    assert main(["eval", str(tmp_path / "nothing"), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("plgslam eval: error:") and message in err and err.count("\n") == 1


def test_associate_takes_the_nearest_gt_stamp_within_the_gap():
    gt = _path(4)
    out = scoring.associate([0.101, 0.31, 0.5], [0.3, 0.0, 0.1, 0.2], gt)    # GT stamps out of order
    np.testing.assert_array_equal(out[0], gt[2])
    np.testing.assert_array_equal(out[1], gt[0])
    assert np.isnan(out[2]).all()                                            # 0.2 s from any GT stamp
