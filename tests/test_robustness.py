"""Bad frames and bad data: each gets a clear message, and the run survives or stops cleanly
with its checkpoint."""
import json

import cv2
import numpy as np
import pytest
import torch

from plgslam.config import load_config
from plgslam.datasets import DatasetError, SyntheticScene
from plgslam.runner import CHECKPOINT, run_to_folder
from plgslam.slam import SLAM

FAST = ["device=cpu", "backend=torch", "field.channels=8", "field.geo_voxels=[0.24, 0.12]",
        "field.app_voxels=[0.24, 0.12]", "render.n_stratified=16", "tracking.pixels=150", "tracking.iters=3",
        "mapping.pixels=300", "mapping.iters=3", "mapping.first_iters=10", "global_ba.iters=2",
        "submaps.init_iters=5", "mesh.voxel=0.25"]


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene(width=40, height=30, n_frames=6)


def write_folder(root, scene, n):
    """The scene's first ``n`` frames as a generic folder: rgb/, depth/ (/ 5000), intrinsics.txt."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(n):
        f, t = scene[i], 1000.0 + i / 30
        cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"depth/{t:.6f}.png"), np.round(f.depth * 5000).astype(np.uint16))
    K = scene.intrinsics
    (root / "intrinsics.txt").write_text(f"{K.fx} {K.fy} {K.cx} {K.cy} 5000\n")
    return sorted((root / "depth").iterdir())


@pytest.mark.slow
def test_depth_in_millimetres_is_detected_and_converted(scene):
    a = SLAM(load_config(None, FAST), scene.intrinsics)
    b = SLAM(load_config(None, FAST), scene.intrinsics)
    f = scene[0]
    Ta = a.track(f.rgb, f.depth)
    with pytest.warns(UserWarning, match="millimetres"):
        Tb = b.track(f.rgb, f.depth * 1000.0)
    np.testing.assert_allclose(Ta, Tb)
    assert abs(b.max_depth - a.max_depth) < 1e-3


@pytest.mark.parametrize("bad", ["zeros", "nan"])
def test_frame_without_depth_mid_run_is_a_flagged_failure(scene, bad):
    slam = SLAM(load_config(None, FAST), scene.intrinsics)
    poses = [slam.track(scene[i].rgb, scene[i].depth) for i in range(3)]
    empty = np.zeros_like(scene[3].depth) if bad == "zeros" else np.full_like(scene[3].depth, np.nan)
    T = slam.track(scene[3].rgb, empty)
    assert slam.failures == [3]
    assert any(f == 3 and "tracking failed" in e and "valid depth" in e for f, e, _ in slam.events)
    # the fallback is the constant-velocity prediction from the two previous poses
    pred = poses[2] @ np.linalg.inv(poses[1]) @ poses[2]
    np.testing.assert_allclose(T[:3, 3], pred[:3, 3], atol=1e-4)
    assert np.isfinite(slam.track(scene[4].rgb, scene[4].depth)).all()    # and the run goes on


def test_corrupt_png_stops_cleanly_with_a_checkpoint_or_is_skipped(tmp_path, scene):
    depth_files = write_folder(tmp_path / "seq", scene, 5)
    depth_files[3].write_bytes(b"\x89PNG not really")
    out = tmp_path / "run"
    with pytest.raises(DatasetError, match=depth_files[3].name):
        run_to_folder(tmp_path / "seq", out, overrides=FAST, quiet=True, checkpoint_every=1)
    assert (out / CHECKPOINT).is_file()
    assert len(SLAM.load(out / CHECKPOINT).refs) == 3                     # frames 0-2 kept
    m = run_to_folder(tmp_path / "seq", tmp_path / "run2", overrides=FAST, quiet=True,
                      dataset_options={"on_bad_frame": "skip"})
    assert m["bad_frames_skipped"] == 1 and m["frames"] == 5
    assert json.loads((tmp_path / "run2" / "metrics.json").read_text())["bad_frames_skipped"] == 1


def test_resume_continues_a_stopped_run(tmp_path, scene):
    depth_files = write_folder(tmp_path / "seq", scene, 5)
    good = depth_files[3].read_bytes()
    depth_files[3].write_bytes(b"broken")
    out = tmp_path / "run"
    with pytest.raises(DatasetError):
        run_to_folder(tmp_path / "seq", out, overrides=FAST, quiet=True)
    depth_files[3].write_bytes(good)                                      # the user repairs the file
    m = run_to_folder(None, out, quiet=True, resume=True)
    assert m["frames"] == 5
    rows = [r for r in open(out / "trajectory.txt").read().splitlines() if r and not r.startswith("#")]
    assert len(rows) == 5


@pytest.mark.parametrize("extra", [[], pytest.param(["submaps.size=0.04", "submaps.hysteresis=0.0"], marks=pytest.mark.slow)],
                         ids=["one-submap", "switching"])
def test_resumed_run_equals_an_uninterrupted_run(tmp_path, scene, extra):
    """On CPU with a seed, save at frame 3 + load + continue gives the uninterrupted trajectory
    bit for bit (RNG states, optimiser state, keyframes, submaps and global BA counters)."""
    cfg = load_config(None, FAST + ["mapping.keyframe_every=2", "global_ba.every_keyframes=1", *extra])
    whole = SLAM(cfg, scene.intrinsics)
    for i in range(6):
        whole.track(scene[i].rgb, scene[i].depth, scene[i].timestamp)
    first = SLAM(cfg, scene.intrinsics)
    for i in range(3):
        first.track(scene[i].rgb, scene[i].depth, scene[i].timestamp)
    first.save(tmp_path / "ckpt.pt")
    second = SLAM.load(tmp_path / "ckpt.pt")
    for i in range(3, 6):
        second.track(scene[i].rgb, scene[i].depth, scene[i].timestamp)
    assert len(whole.events) == len(second.events) and (not extra or len(whole.submaps) > 1)
    np.testing.assert_array_equal(second.trajectory(), whole.trajectory())


@pytest.mark.slow
def test_a_checkpoint_saved_on_another_device_loads_and_runs_on(tmp_path, scene):
    """A CUDA run's ray generator state (16 bytes, not the CPU's 5056) used to stop SLAM.load
    with a RuntimeError from torch; it now seeds the CPU generator, and the run continues."""
    from plgslam import checkpoint
    slam = SLAM(load_config(None, FAST), scene.intrinsics)
    for i in range(3):
        slam.track(scene[i].rgb, scene[i].depth, scene[i].timestamp)
    slam.save(tmp_path / "cpu.pt")
    meta, st, field_of = checkpoint.read(tmp_path / "cpu.pt")
    st["mapper"]["rays"] = torch.arange(16, dtype=torch.uint8)       # the size of a CUDA generator's state
    del st["config"], st["intrinsics"]                                    # kept in meta.json
    checkpoint.write(tmp_path / "cuda.pt", meta, st, [field_of(i) for i in range(meta["submaps"])])
    back = SLAM.load(tmp_path / "cuda.pt")
    for i in range(3, 5):
        back.track(scene[i].rgb, scene[i].depth, scene[i].timestamp)
    assert len(back.trajectory()) == 5 and np.isfinite(back.trajectory()).all()
