"""Dataset loaders: fixtures written in each published layout, the real TUM teddy clip, bad input."""
import json
import os
import pathlib
import warnings

import cv2
import numpy as np
import pytest

from plgslam.datasets import (AzureDataset, DatasetError, FolderDataset, Intrinsics, ReplicaDataset,
                              ScanNetDataset, SevenScenesDataset, SyntheticScene, TUMDataset, detect_format,
                              open_dataset)
from plgslam.datasets.base import quat_to_rot, rot_to_quat, slerp

ROOT = pathlib.Path(__file__).resolve().parents[1]
TEDDY = pathlib.Path(os.environ.get("PLGSLAM_TUM_TEDDY", ROOT.parent / "shared" / "data" / "tum_fr3_teddy"))
needs_teddy = pytest.mark.skipif(not (TEDDY / "rgb.txt").is_file(), reason=f"TUM teddy clip not found at {TEDDY}")
W, H = 32, 24


# ----------------------------------------------------------------------------- fixture writers
def _rgb(k, w=W, h=H):
    rng = np.random.default_rng(k)
    return rng.integers(0, 255, (h, w, 3), dtype=np.uint8)


def _depth_u16(k, scale, w=W, h=H, metres=1.5):
    d = np.full((h, w), metres + 0.1 * k) * scale
    d[0, 0] = 0
    return d.astype(np.uint16)


def _write(path, img):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img[..., ::-1] if img.ndim == 3 else img)


def _pose(k):
    T = np.eye(4)
    c, s = np.cos(0.1 * k), np.sin(0.1 * k)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [0.1 * k, 0.2, 0.3]
    return T


def make_tum(root, n=4, with_assoc=False):
    root.mkdir(parents=True, exist_ok=True)
    rgb, dep, gt = ["# color images", "# x", "# timestamp filename"], ["# depth", "# x", "# t f"], ["# gt", "# x", "# t"]
    for k in range(n):
        t = 100.0 + 0.1 * k
        _write(root / f"rgb/{t:.6f}.png", _rgb(k))
        _write(root / f"depth/{t + 0.005:.6f}.png", _depth_u16(k, 5000))
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
    for j in range(int(n * 10) + 10):  # 100 Hz GT, translation linear in time
        t = 99.95 + 0.01 * j
        q = rot_to_quat(_pose(0)[:3, :3])
        gt.append(f"{t:.4f} {t - 100:.4f} 0.5 1.0 " + " ".join(f"{v:.6f}" for v in q))
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(dep) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    if with_assoc:
        lines = [f"{a.split()[0]} {a.split()[1]} {b.split()[0]} {b.split()[1]}" for a, b in zip(rgb[3:], dep[3:])]
        (root / "associations.txt").write_text("\n".join(lines[:-1]) + "\n")  # one frame fewer
    return root


def make_replica(root, n=3, cam=True):
    for k in range(n):
        _write(root / f"results/frame{k:06d}.jpg", _rgb(k))
        _write(root / f"results/depth{k:06d}.png", _depth_u16(k, 6553.5))
    (root / "traj.txt").write_text("\n".join(" ".join(f"{v:.6f}" for v in _pose(k).ravel()) for k in range(n)) + "\n")
    if cam:
        (root / "cam_params.json").write_text(json.dumps(
            {"camera": {"w": W, "h": H, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "scale": 6553.5}}))
    return root


def make_scannet(root, n=3):
    for k in range(n):
        _write(root / f"color/{k}.jpg", _rgb(k, 2 * W, 2 * H))
        _write(root / f"depth/{k}.png", _depth_u16(k, 1000))
        T = _pose(k) if k != 1 else np.full((4, 4), -np.inf)
        (root / "pose").mkdir(exist_ok=True)
        np.savetxt(root / f"pose/{k}.txt", T)
    (root / "intrinsic").mkdir()
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 60.0, 62.0, 31.5, 23.5
    np.savetxt(root / "intrinsic/intrinsic_color.txt", K)
    return root


def make_7scenes(root, n=3):
    for k in range(n):
        base = root / "seq-01" / f"frame-{k:06d}"
        _write(base.with_name(base.name + ".color.png"), _rgb(k, 640, 480))
        d = _depth_u16(k, 1000, 640, 480)
        d[1, 1] = 65535
        _write(base.with_name(base.name + ".depth.png"), d)
        np.savetxt(base.with_name(base.name + ".pose.txt"), _pose(k))
    return root


def make_azure(root, n=3):
    log = []
    for k in range(n):
        _write(root / f"color/{k:05d}.jpg", _rgb(k))
        _write(root / f"depth/{k:05d}.png", _depth_u16(k, 1000))
        log += [f"{k} {k} {k + 1}"] + [" ".join(f"{v:.8f}" for v in row) for row in _pose(k)]
    (root / "scene").mkdir()
    (root / "scene/trajectory.log").write_text("\n".join(log) + "\n")
    K = [[28.0, 0, 15.0], [0, 29.0, 11.0], [0, 0, 1]]
    (root / "intrinsic.json").write_text(json.dumps({"width": W, "height": H,
                                                     "intrinsic_matrix": np.array(K).T.ravel().tolist()}))
    return root


def make_folder(root, n=3, intr="fx fy cx cy"):
    for k in range(n):
        _write(root / f"rgb/{k:04d}.png", _rgb(k))
        _write(root / f"depth/{k:04d}.png", _depth_u16(k, 1000))
    if intr == "fx fy cx cy":
        (root / "intrinsics.txt").write_text("30 31 15.5 11.5 1000\n")
    (root / "poses.txt").write_text("\n".join(" ".join(map(str, _pose(k).ravel())) for k in range(n)) + "\n")
    return root


# ----------------------------------------------------------------------------- Intrinsics
def test_intrinsics_K_scaled_cropped():
    K = Intrinsics(500, 510, 319.5, 239.5, 640, 480)
    assert K.K.dtype == np.float64 and K.K[0, 0] == 500 and K.K[1, 2] == 239.5
    h = K.scaled(0.5)
    assert (h.width, h.height, h.fx, h.cx, h.cy) == (320, 240, 250, 159.5, 119.5)
    assert K.scaled((320, 240)) == h
    c = K.cropped(10)
    assert (c.width, c.height, c.cx, c.cy, c.fx) == (620, 460, 309.5, 229.5, 500)
    with pytest.raises(Exception):
        K.fx = 1  # frozen


@pytest.mark.parametrize("kw,field", [(dict(width=0), "width"), (dict(fx=-1), "fx"), (dict(fy=0), "fy"),
                                      (dict(cx=700), "cx"), (dict(cy=-5), "cy"), (dict(height=2.5), "height")])
def test_intrinsics_validation_names_field(kw, field):
    args = dict(fx=500, fy=500, cx=320, cy=240, width=640, height=480) | kw
    with pytest.raises(ValueError, match=field):
        Intrinsics(**args)


def test_quaternion_roundtrip_and_slerp():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, 3:])
    R = quat_to_rot(q)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(rot_to_quat(R), q, atol=1e-9)
    a, b = rot_to_quat(np.eye(3)), rot_to_quat(_pose(5)[:3, :3])  # 0.5 rad about z
    assert np.allclose(quat_to_rot(slerp(a, b, 0.5)), _pose(2.5)[:3, :3], atol=1e-9)


# ----------------------------------------------------------------------------- loaders
def _check_frame(f, w=W, h=H):
    assert f.rgb.shape == (h, w, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (h, w) and f.depth.dtype == np.float32
    assert f.depth.min() >= 0 and np.isfinite(f.depth).all()


def test_tum_fixture_associates_and_interpolates(tmp_path):
    ds = open_dataset(make_tum(tmp_path / "rgbd_dataset_freiburg1_xyz"))
    assert isinstance(ds, TUMDataset) and len(ds) == 4 and ds.has_gt
    assert ds.intrinsics.fx == 517.3  # freiburg1 defaults, but the fixture images are 32x24:
    with pytest.raises(DatasetError, match="intrinsics are for 640x480"):
        ds[0]
    K = Intrinsics(30, 30, 15.5, 11.5, W, H)
    ds = TUMDataset(tmp_path / "rgbd_dataset_freiburg1_xyz", intrinsics=K, pose_interp="linear")
    f = ds[2]
    _check_frame(f)
    assert abs(f.depth[5, 5] - 1.7) < 1e-3 and f.depth[0, 0] == 0
    assert abs(f.timestamp - 100.2) < 1e-9
    assert np.allclose(f.pose[:3, 3], [0.2, 0.5, 1.0], atol=1e-6)  # interpolated GT at t = 100.2
    near = TUMDataset(tmp_path / "rgbd_dataset_freiburg1_xyz", intrinsics=K, pose_interp="nearest")
    assert abs(near[2].pose[0, 3] - 0.2) <= 0.005 + 1e-9
    assert TUMDataset(tmp_path / "rgbd_dataset_freiburg1_xyz", intrinsics=K).intrinsics == K


def test_tum_intrinsics_by_sequence_name(tmp_path):
    for name, fx in (("x_fr2_desk", 520.9), ("freiburg3_long", 535.4), ("mystery", 525.0)):
        assert TUMDataset(make_tum(tmp_path / name, n=2)).intrinsics.fx == fx


def test_tum_associations_file_and_max_time_diff(tmp_path):
    root = make_tum(tmp_path / "seq", with_assoc=True)
    assert len(TUMDataset(root)) == 3  # associations.txt lists one frame fewer
    assert len(TUMDataset(root, use_associations=False)) == 4
    assert len(TUMDataset(root, use_associations=False, max_time_diff=0.02)) == 4
    with pytest.raises(DatasetError, match="no colour/depth pair"):
        TUMDataset(root, use_associations=False, max_time_diff=0.001)


def test_options_stride_range_resize_crop_maxdepth(tmp_path):
    root = make_folder(tmp_path / "f", n=6)
    ds = open_dataset(root, stride=2, start=1, end=6, resize=(16, 12), crop_edge=2, max_depth=1.65)
    assert len(ds) == 3 and np.allclose(ds.timestamps, [1 / 30, 3 / 30, 5 / 30])
    f = ds[1]
    _check_frame(f, 12, 8)
    assert ds.intrinsics == Intrinsics(30, 31, 15.5, 11.5, W, H).scaled((16, 12)).cropped(2)
    assert f.index == 1 and np.allclose(f.pose, _pose(3))
    assert (f.depth == 0).all()  # frame 3 is at 1.8 m > max_depth
    assert (ds[0].depth > 0).all() and np.allclose(ds.gt_poses(), [_pose(1), _pose(3), _pose(5)])
    assert [g.index for g in ds] == [0, 1, 2] and ds[-1].index == 2
    with pytest.raises(IndexError):
        ds[3]


def test_replica(tmp_path):
    ds = open_dataset(make_replica(tmp_path / "room0"))
    assert isinstance(ds, ReplicaDataset) and len(ds) == 3 and ds.depth_scale == 6553.5
    f = ds[1]
    _check_frame(f)
    assert abs(f.depth[3, 3] - 1.6) < 1e-3 and np.allclose(f.pose, _pose(1))
    plain = ReplicaDataset(make_replica(tmp_path / "room1", cam=False))
    assert plain.intrinsics == Intrinsics(600, 600, 599.5, 339.5, 1200, 680)
    with pytest.raises(DatasetError, match=r"frame000000.*intrinsics are for 1200x680"):
        plain[0]


def test_scannet_resizes_colour_to_depth(tmp_path):
    ds = open_dataset(make_scannet(tmp_path / "scene0000_00"))
    assert isinstance(ds, ScanNetDataset) and len(ds) == 3
    assert ds.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, W, H)  # colour K scaled by 1/2
    _check_frame(ds[0])
    assert ds[1].pose is None and np.isnan(ds.gt_poses()[1]).all() and np.allclose(ds[2].pose, _pose(2))


def test_7scenes(tmp_path):
    ds = open_dataset(make_7scenes(tmp_path / "chess"))
    assert isinstance(ds, SevenScenesDataset) and ds.name == "chess/seq-01" and len(ds) == 3
    assert ds.intrinsics == Intrinsics(585, 585, 320, 240, 640, 480)
    f = ds[0]
    _check_frame(f, 640, 480)
    assert f.depth[1, 1] == 0 and abs(f.depth[5, 5] - 1.5) < 1e-6 and np.allclose(f.pose, _pose(0))
    assert len(SevenScenesDataset(tmp_path / "chess" / "seq-01")) == 3


def test_azure(tmp_path):
    ds = open_dataset(make_azure(tmp_path / "apartment"))
    assert isinstance(ds, AzureDataset) and len(ds) == 3
    assert ds.intrinsics == Intrinsics(28, 29, 15, 11, W, H)
    f = ds[2]
    _check_frame(f)
    assert np.allclose(f.pose, _pose(2), atol=1e-7) and abs(f.depth[4, 4] - 1.7) < 1e-6


def test_folder_variants(tmp_path):
    root = make_folder(tmp_path / "f")
    ds = open_dataset(root)
    assert isinstance(ds, FolderDataset) and ds.intrinsics == Intrinsics(30, 31, 15.5, 11.5, W, H)
    (root / "intrinsics.txt").unlink()
    (root / "intrinsics.yaml").write_text("fx: 30\nfy: 30\ncx: 15\ncy: 11\ndepth_scale: 500\n")
    ds = open_dataset(root)
    assert ds.depth_scale == 500 and abs(ds[0].depth[3, 3] - 3.0) < 1e-6
    np.save(root / "depth" / "0000.npy", np.full((H, W), np.nan, np.float32))
    (root / "depth" / "0000.png").unlink()
    assert (open_dataset(root)[0].depth == 0).all()  # NaN -> 0


def test_detect_format_and_demo(tmp_path):
    assert detect_format(make_tum(tmp_path / "a", n=1)) == "tum"
    assert detect_format(make_replica(tmp_path / "b", n=1)) == "replica"
    assert detect_format(make_scannet(tmp_path / "c", n=1)) == "scannet"
    assert detect_format(make_7scenes(tmp_path / "d", n=1)) == "7scenes"
    assert detect_format(make_azure(tmp_path / "e", n=1)) == "azure"
    assert detect_format(make_folder(tmp_path / "f", n=1)) == "folder"
    demo = open_dataset("demo")
    assert isinstance(demo, SyntheticScene) and len(demo) == 100 and demo.name == "synthetic"


# ----------------------------------------------------------------------------- real data
@needs_teddy
def test_tum_teddy():
    ds = open_dataset(TEDDY)
    assert isinstance(ds, TUMDataset) and len(ds) == 95 and ds.has_gt
    assert ds.intrinsics == Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)
    gt = ds.gt_poses()
    assert gt.shape == (95, 4, 4) and np.isfinite(gt).all()
    assert np.allclose(gt[:, :3, :3] @ gt[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-6)
    assert abs(ds.timestamps[0] - 1341841873.405959) < 1e-6 and abs(ds.timestamps[-1] - 1341841879.970851) < 1e-6  # colour stamps
    assert np.allclose(gt[0, :3, 3], [-2.1837, 0.6821, 1.4854])  # GT line 10 ms after frame 0
    depths = np.concatenate([ds[i].depth.ravel() for i in range(0, 95, 10)])
    v = depths[depths > 0]
    p5, p50, p95 = np.percentile(v, [5, 50, 95])  # README: about 0.85 - 5.9 m, 23% zeros
    assert 0.5 < p5 < 1.0 and 1.5 < p50 < 4.0 and 5.0 < p95 < 8.0 and v.max() < 10.5, (p5, p50, p95)
    assert 0.15 < (depths == 0).mean() < 0.35
    f = ds[10]
    _check_frame(f, 640, 480)
    assert np.allclose(f.pose, gt[10])
    lin = TUMDataset(TEDDY, pose_interp="linear", use_associations=False)
    assert len(lin) == 95 and np.abs(lin.gt_poses()[:, :3, 3] - gt[:, :3, 3]).max() < 0.02


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_dataset_error_naming_file(tmp_path):
    assert issubclass(DatasetError, ValueError)
    with pytest.raises(DatasetError, match="no such folder"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty folder"):
        open_dataset(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="unrecognised"):
        open_dataset(tmp_path / "junk")

    root = make_folder(tmp_path / "f", n=5)
    (root / "rgb" / "0001.png").write_bytes(b"not an image")  # corrupt colour
    (root / "depth" / "0002.png").unlink()  # missing depth
    _write(root / "depth" / "0002.png", np.zeros((H, W), np.uint8))  # 8-bit depth
    _write(root / "rgb" / "0003.png", _rgb(3, W + 2, H))  # size mismatch
    ds = open_dataset(root)
    with pytest.raises(DatasetError, match=r"0001\.png.*cannot decode"):
        ds[1]
    with pytest.raises(DatasetError, match=r"0002\.png.*uint8, expected uint16"):
        ds[2]
    with pytest.raises(DatasetError, match=r"0003\.png.*34x24 but depth is 32x24"):
        ds[3]
    (root / "depth" / "0004.png").unlink()
    with pytest.raises(DatasetError, match=r"0004\.png.*not found"):
        ds[4]
    _write(root / "depth" / "0004.png", _depth_u16(4, 1000))
    (root / "intrinsics.txt").write_text("30 31 99 11.5\n")  # cx outside the 32-pixel image
    with pytest.raises(DatasetError, match=r"intrinsics.txt.*cx"):
        open_dataset(root)
    (root / "intrinsics.txt").write_text("30 31\n")
    with pytest.raises(DatasetError, match=r"intrinsics.txt.*bad intrinsics"):
        open_dataset(root)


def test_on_bad_frame_skip_and_mm_warning(tmp_path):
    root = make_folder(tmp_path / "f", n=4)
    (root / "rgb" / "0001.png").write_bytes(b"corrupt")
    (root / "rgb" / "0003.png").write_bytes(b"corrupt")
    ds = open_dataset(root, on_bad_frame="skip")
    with pytest.warns(UserWarning, match="0001.png"):
        f = ds[1]
    assert f.index == 1 and np.allclose(f.pose, _pose(2)) and ds.bad_frames == [1]
    with pytest.warns(UserWarning, match="0003.png"):
        assert np.allclose(ds[3].pose, _pose(2))  # last frame bad: previous good one
    assert sorted(ds.bad_frames) == [1, 3]
    ds = open_dataset(root, depth_scale=1.0)  # millimetres read as metres
    with pytest.warns(UserWarning, match="millimetres"):
        ds[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        open_dataset(root)[0]


def test_tum_lines_out_of_time_order_are_refused_with_the_line(tmp_path):
    root = make_tum(tmp_path / "tum", n=4)
    lines = (root / "rgb.txt").read_text().splitlines()
    lines[4], lines[5] = lines[5], lines[4]                 # frames 1 and 2 swapped (lines 5 and 6)
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:6: timestamp 100\.100000 is not after the line before") as e:
        open_dataset(root)
    assert "\n" not in str(e.value)
    (root / "rgb.txt").write_text("\n".join(lines[:4] + ["soon rgb/x.png"]) + "\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:5: timestamp 'soon' is not a number"):
        open_dataset(root)


@pytest.mark.parametrize("name", ["/etc/passwd", "../outside.png", "rgb/../../outside.png", "C:\\x.png"])
def test_tum_file_names_outside_the_dataset_are_refused(tmp_path, name):
    root = make_tum(tmp_path / "tum", n=3)
    _write(tmp_path / "outside.png", _rgb(0))               # a readable image beside the dataset
    lines = (root / "rgb.txt").read_text().splitlines()
    lines[4] = f"{lines[4].split()[0]} {name}"
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt:5: .* is outside the dataset folder"):
        open_dataset(root)
    (root / "rgb.txt").write_text("\n".join(lines[:4] + lines[5:]) + "\n")
    assert len(open_dataset(root)) == 2                     # the other lines are fine
