"""Threaded mode (tracking in the caller's thread, mapping in a worker) on tiny synthetic sequences (CPU)."""
import threading

import numpy as np
import pytest
import torch

from plgslam import eval as ev
from plgslam.config import ConfigError, load_config
from plgslam.datasets import SyntheticScene
from plgslam.runner import CHECKPOINT, run_to_folder
from plgslam.config import threaded_mode
from plgslam.slam import SLAM
from plgslam.threads import MappingThread, MappingThreadError

from _common import FAST_SLAM

W, H = 40, 30
FAST = FAST_SLAM                          #: the small, fast configuration of _common


def _threaded(*extra):
    return load_config(None, FAST + ["mode=threaded"] + list(extra))


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene(width=W, height=H, n_frames=12)


def _gate_mapping(slam, monkeypatch):
    """Make the mapper's local BA wait for the returned event (frames queue up behind it)."""
    gate, run = threading.Event(), slam.mapper.run

    def gated(*a, **k):
        assert gate.wait(30), "test gate never opened"
        return run(*a, **k)
    monkeypatch.setattr(slam.mapper, "run", gated)
    return gate


# ---- mode selection and config -------------------------------------------------------------

def test_sequential_is_the_default_on_cpu():
    assert load_config().mode == "auto"
    assert SLAM(load_config(None, FAST)).mode == "sequential"
    assert SLAM(load_config(None, FAST + ["mode=threaded"])).mode == "threaded"
    assert threaded_mode("auto", torch.device("cuda")) and not threaded_mode("auto", torch.device("cpu"))
    assert not threaded_mode("sequential", torch.device("cuda"))


@pytest.mark.parametrize("override, message", [
    ("mode=parallel", "mode must be one of auto | sequential | threaded, got 'parallel'"),
    ("mode=threads", "did you mean 'threaded'"),
    ("mode=1", "mode must be a string"),
    ("mapping_queue=0", "mapping_queue must be >= 1"),
])
def test_config_rejects_bad_mode(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


# ---- a threaded run ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def threaded_run(scene):
    slam = SLAM(_threaded("mapping.first_iters=100", "mapping_queue=4"))
    return slam, slam.run(scene)


def test_threaded_run_gives_finite_rigid_poses(threaded_run, scene):
    slam, res = threaded_run
    assert slam.mode == "threaded" and slam.view.worker is not None and slam.view.worker.pending == 0
    assert res.poses.shape == (12, 4, 4) and np.isfinite(res.poses).all()
    np.testing.assert_allclose(res.poses[0], np.eye(4), atol=1e-6)
    R = res.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(res.poses[:, 3], np.broadcast_to([0, 0, 0, 1], (12, 4)), atol=0)
    np.testing.assert_allclose(res.timestamps, [scene[i].timestamp for i in range(12)])
    assert [k.frame for k in slam.keyframes.frames] == [0, 4, 8]       # the sequential mode's keyframes
    assert len(slam.refs) == 12 and not slam.view.pending
    np.testing.assert_array_equal(slam.trajectory(), res.poses)


def test_threaded_run_ate_bound(threaded_run):
    _, res = threaded_run
    a = ev.ate(res.poses, res.gt_poses)
    # the bound of tests/test_slam.py (a static camera scores 8.8 cm on this path). Measured with this
    # config over seeds 0-3: rmse 1.7-3.3 cm (max 2.3-5.2 cm; seed 0: 2.2 cm in 5 of 5 runs); the
    # sequential mode 1.6-2.5 cm (max 2.7-4.2 cm)
    assert a["rmse_cm"] < 4.0 and a["max_cm"] < 8.0, a["rmse_cm"]


def test_tracker_reads_a_frozen_copy_of_the_active_field(threaded_run):
    slam, _ = threaded_run
    live, snap = slam.field, slam.view.field
    assert snap is not live and snap.features.data_ptr() != live.features.data_ptr()
    assert snap.features.grad is None
    torch.testing.assert_close(snap.features, live.features.detach(), rtol=0, atol=0)   # refreshed by the last map
    assert torch.equal(snap.seen, live.seen)


def test_state_dict_and_mesh_after_a_threaded_run(threaded_run, tmp_path):
    slam, res = threaded_run
    assert np.isfinite(res.mesh.vertices).all()
    slam.save(tmp_path / "s.pt")
    back = SLAM.load(tmp_path / "s.pt")
    np.testing.assert_array_equal(back.trajectory(), res.poses)


@pytest.mark.parametrize("extra", [
    ["submaps.enabled=false"],                                                   # one map that grows
    ["submaps.size=0.05", "submaps.hysteresis=0.01", "submaps.margin=2.0"],     # switches at frames 3, 5
], ids=["single-map", "switching"])
def test_threaded_submap_updates_reach_the_tracker(scene, extra):
    slam = SLAM(_threaded(*extra))
    res = slam.run(scene, max_frames=6)
    assert np.isfinite(res.poses).all() and len(slam.refs) == 6
    if "submaps.enabled=false" not in extra:
        assert len([e for e in slam.events if e[1] == "allocated"]) >= 2 and slam.timings["global_ba"] > 0
    live, snap = slam.field, slam.view.field
    assert snap.cells == live.cells and torch.equal(snap.lo, live.lo)            # a copy of the active field
    torch.testing.assert_close(snap.features, live.features.detach(), rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA only")
def test_threaded_cuda_run(scene):
    slam = SLAM(_threaded("device=cuda", "mapping.first_iters=100", "mapping_queue=4"))
    res = slam.run(scene)
    a = ev.ate(res.poses, res.gt_poses)
    assert np.isfinite(res.poses).all() and a["rmse_cm"] < 4.0 and a["max_cm"] < 8.0, a   # the CPU test's bound
    torch.testing.assert_close(slam.view.field.features, slam.field.features.detach(), rtol=0, atol=0)


# ---- the queue: bounded, drained by flush ---------------------------------------------------

def test_queue_is_bounded_and_flush_drains_it(scene, monkeypatch):
    slam = SLAM(_threaded("mapping_queue=3"), scene.intrinsics)
    slam.track(scene[0].rgb, scene[0].depth)                   # frame 0 maps in the caller's thread
    gate = _gate_mapping(slam, monkeypatch)
    for i in range(1, 7):                                      # frame 4's local BA waits at the gate
        slam.track(scene[i].rgb, scene[i].depth)
    assert slam.view.worker.pending == 3 and len(slam.refs) == 4  # queued: 4 (in hand), 5, 6
    blocked = threading.Thread(target=slam.track, args=(scene[7].rgb, scene[7].depth))
    blocked.start()
    blocked.join(0.5)
    assert blocked.is_alive()                                  # frame 7 waits for room in the queue
    gate.set()
    blocked.join(30)
    slam.flush()
    assert slam.view.worker.pending == 0 and len(slam.refs) == 8 and slam.timestamps == list(map(float, range(8)))
    assert slam.trajectory().shape == (8, 4, 4) and np.isfinite(slam.trajectory()).all()
    slam.close()
    assert slam.view.worker is None
    slam.track(scene[8].rgb, scene[8].depth)                   # a new mapping thread takes over
    slam.flush()
    assert len(slam.refs) == 9


def test_trajectory_includes_queued_frames(scene, monkeypatch):
    slam = SLAM(_threaded(), scene.intrinsics)
    poses = [slam.track(scene[0].rgb, scene[0].depth)]
    gate = _gate_mapping(slam, monkeypatch)
    poses += [slam.track(scene[i].rgb, scene[i].depth) for i in range(1, 6)]
    for _ in range(3000):                                      # frames 1-3 map at once, 4 waits at the gate
        if len(slam.refs) == 4:
            break
        threading.Event().wait(0.01)
    traj = slam.trajectory()                                   # does not wait for the mapping thread
    assert len(slam.refs) == 4 and traj.shape == (6, 4, 4)
    np.testing.assert_array_equal(traj[4:], np.stack(poses[4:]))   # queued: the tracked poses
    np.testing.assert_allclose(traj[:4], np.stack(poses[:4]), atol=1e-5)
    gate.set()
    slam.flush()
    assert slam.trajectory().shape == (6, 4, 4) and len(slam.refs) == 6


# ---- failures and interrupts ----------------------------------------------------------------

def test_exception_in_the_mapping_thread_surfaces_in_the_caller(scene, monkeypatch):
    slam = SLAM(_threaded(), scene.intrinsics)
    slam.track(scene[0].rgb, scene[0].depth)

    def boom(*a, **k):
        raise RuntimeError("boom in local BA")
    monkeypatch.setattr(slam.mapper, "run", boom)              # frame 4 is the next one mapped
    with pytest.raises(MappingThreadError, match=r"mapping thread failed on frame 4: RuntimeError: boom") as e:
        for i in range(1, 12):
            slam.track(scene[i].rgb, scene[i].depth)
        slam.flush()
    assert isinstance(e.value.__cause__, RuntimeError)
    assert not slam.view.worker.thread.is_alive()
    for call in (lambda: slam.track(scene[0].rgb, scene[0].depth), slam.flush, slam.mesh):
        with pytest.raises(MappingThreadError, match="frame 4"):   # it stays failed, never silent
            call()
    assert len(slam.state_dict()["refs"]) == 4                 # a checkpoint can still be written


def test_ctrl_c_while_tracking_stops_the_mapping_thread(scene, monkeypatch, tmp_path):
    slam = SLAM(_threaded(), scene.intrinsics)
    slam.track(scene[0].rgb, scene[0].depth)
    gate = _gate_mapping(slam, monkeypatch)
    for i in range(1, 7):
        slam.track(scene[i].rgb, scene[i].depth)               # 4 in hand, 5 and 6 queued
    worker = slam.view.worker.thread
    track = slam.tracker.track

    def interrupted(*a, **k):
        threading.Timer(0.2, gate.set).start()                 # the frame in hand finishes meanwhile
        raise KeyboardInterrupt
    monkeypatch.setattr(slam.tracker, "track", interrupted)
    with pytest.raises(KeyboardInterrupt):
        slam.track(scene[7].rgb, scene[7].depth)
    assert not worker.is_alive() and slam.view.worker is None
    assert len(slam.refs) == 5 and slam.frames_in() == 5      # queued frames 5 and 6 dropped
    slam.save(tmp_path / "c.pt")
    monkeypatch.setattr(slam.tracker, "track", track)
    back = SLAM.load(tmp_path / "c.pt")
    for s in (slam, back):                                     # both go on at frame 5
        s.track(scene[5].rgb, scene[5].depth)
        s.flush()
        assert len(s.refs) == 6 and s.timestamps[-1] == 5.0


class _InterruptedScene(SyntheticScene):
    """The scene, with Ctrl-C pressed while frame ``stop_at`` loads."""

    def __init__(self, stop_at, **kw):
        super().__init__(**kw)
        self.stop_at = stop_at

    def __getitem__(self, i):
        if i == self.stop_at:
            raise KeyboardInterrupt
        return super().__getitem__(i)


def test_runner_checkpoint_on_ctrl_c_in_threaded_mode(tmp_path):
    data = _InterruptedScene(6, width=W, height=H, n_frames=8)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_to_folder(data, out, overrides=FAST + ["mode=threaded"], quiet=True, checkpoint_every=0)
    slam = SLAM.load(out / CHECKPOINT)
    assert len(slam.refs) == 6 and slam.mode == "threaded"     # the queue was mapped before saving
    data.stop_at = None
    res = slam.run(data)
    assert res.poses.shape == (8, 4, 4) and np.isfinite(res.poses).all()


def test_mapping_thread_ends_with_its_owner():
    class Owner:
        def work(self, job):
            pass
    owner = Owner()
    t = MappingThread(owner.work, 2)
    t.put(1)
    t.flush()
    del owner
    t.put(2)                                                   # no owner: the thread ends, drops the job
    t.wait_idle()
    t.thread.join(5)
    assert not t.thread.is_alive()
    with pytest.raises(ValueError, match="maxsize"):
        MappingThread(Owner().work, 0)


def test_mapping_thread_ends_when_the_slam_is_collected(scene):
    import gc
    slam = SLAM(_threaded("mapping.first_iters=2"), scene.intrinsics)
    for i in range(2):
        slam.track(scene[i].rgb, scene[i].depth)
    worker = slam.view.worker.thread
    assert worker.is_alive() and worker.daemon
    del slam
    gc.collect()
    worker.join(10)
    assert not worker.is_alive()
