"""The tracker's optimisation: its Adam, the CUDA-graph replay against eager execution, the fallback."""
import copy
import logging
import math

from dataclasses import replace

import pytest
import torch

from plgslam import tracker as T
from plgslam.config import FieldConfig, LossConfig, RenderConfig, TrackingConfig
from plgslam.field import TriplaneField
from plgslam.render import rays_world, render_samples, sample_depths

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")


def _ours_and_torch_adam(seed: int, scales) -> tuple[torch.Tensor, torch.Tensor]:
    """Both Adams (lr 1e-2 on the rotation, 3e-2 on the translation, each times ``scales[i]`` at
    step i) on one quartic from zero: (our result, torch's)."""
    target = torch.randn(6, generator=torch.Generator().manual_seed(seed))
    p = torch.zeros(6, requires_grad=True)
    ours = T._Adam(p, ((slice(0, 3), 1e-2), (slice(3, 6), 3e-2)))
    ref_rot, ref_trans = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([{"params": [ref_rot], "lr": 1e-2}, {"params": [ref_trans], "lr": 3e-2}])
    for scale in scales:
        (grad,) = torch.autograd.grad(((p - target) ** 4).sum(), p)
        ours.step(p, grad, scale)
        for group, lr in zip(opt.param_groups, (1e-2, 3e-2)):
            group["lr"] = lr * scale
        opt.zero_grad()
        ((torch.cat([ref_rot, ref_trans]) - target) ** 4).sum().backward()
        opt.step()
    return p.detach(), torch.cat([ref_rot, ref_trans]).detach()


def test_adam_matches_torch_adam_bit_for_bit():
    ours, ref = _ours_and_torch_adam(0, [1.0] * 20)
    # the same float operations in the same order as torch's CPU Adam: the trajectories are identical
    assert torch.equal(ours, ref)
    assert not torch.allclose(ours, torch.zeros(6))


def test_adam_scaled_steps_match_torch_adam_with_a_changing_lr():
    """``step(..., scale)`` is torch's Adam with every group's lr times scale for that step
    (tracking.lr_final's schedule)."""
    ours, ref = _ours_and_torch_adam(1, [0.1 ** (i / 11) for i in range(12)])
    assert torch.equal(ours, ref)
    assert not torch.allclose(ours, torch.zeros(6))


def test_lr_final_is_validated():
    from plgslam.config import ConfigError
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="lr_final"):
            TrackingConfig(lr_final=bad)
    cfg = TrackingConfig(iters=5, lr_final=0.1)
    assert [T.lr_scale(cfg, i) for i in (0, 4)] == [1.0, pytest.approx(0.1)]
    assert T.lr_scale(TrackingConfig(iters=1, lr_final=0.1), 0) == 1.0


def test_graph_backend():
    assert T.graph_backend("torch") == "torch"
    assert T.graph_backend("warp") == "warp"
    assert T.graph_backend("auto") in ("warp", "torch")
    with pytest.raises(RuntimeError, match="taichi.*cannot be captured"):
        T.graph_backend("taichi")


def _problem(device, seed, pixels=256, iters=4, backend="auto"):
    """A random field and one frame's tracking inputs: rays from a camera at the origin."""
    g = torch.Generator().manual_seed(seed)
    cfg = FieldConfig(channels=8, geo_voxels=(0.24, 0.12), app_voxels=(0.24, 0.12))
    with torch.random.fork_rng(devices=[]):                 # the decoders' init draws from the global RNG
        torch.manual_seed(seed)
        field = TriplaneField([-1.0, -1.0, 0.0], [1.0, 1.0, 2.0], cfg, backend=backend, generator=g).to(device)
    tcfg = TrackingConfig(iters=iters, pixels=pixels, cuda_graph=True)
    rcfg = RenderConfig(n_stratified=16, n_surface=4)
    tracker = T.Tracker(tcfg, LossConfig(), rcfg, 0.06, torch.eye(3), seed=seed)
    dirs = torch.cat([torch.rand(pixels, 2, generator=g) - 0.5, torch.ones(pixels, 1)], -1).to(device)
    obs_c = torch.rand(pixels, 3, generator=g).to(device)
    obs_d = (0.8 + torch.rand(pixels, generator=g)).to(device)
    T_init = torch.eye(4, device=device)
    T_init[:3, 3] = 0.01 * torch.randn(3, generator=g).to(device)
    z = torch.stack([sample_depths(obs_d, rcfg, seed=seed + i, backend=backend) for i in range(iters)])
    return tracker, field, (T_init, dirs, obs_c, obs_d, z)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_optimise_lowers_the_loss(seed):
    tracker, field, (T_init, dirs, _, _, z) = _problem("cpu", seed)
    field.requires_grad_(False)
    with torch.no_grad():                                    # a varied map, observed from the identity pose
        field.features.normal_(0, 0.5, generator=torch.Generator().manual_seed(seed))
        seen = render_samples(field, *rays_world(torch.eye(4), dirs), z[0])
    inputs = (T_init, dirs, seen["color"], seen["depth"], z[:1].expand(8, -1, -1))
    tracker.cfg = TrackingConfig(iters=8, pixels=tracker.cfg.pixels)
    best_loss, best_delta = tracker.optimise(field, *inputs)
    tracker.cfg = TrackingConfig(iters=1, pixels=tracker.cfg.pixels)
    start_loss, zero = tracker.optimise(field, *inputs)       # one iteration: the loss at the prediction
    assert float(zero.abs().max()) == 0.0 and bool(best_delta.abs().max() > 0)
    # measured over 12 (global seed, seed) pairs: best / start between 0.964 and 0.997
    assert float(best_loss) < float(start_loss)


@needs_cuda
@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_graph_replay_equals_eager(backend):
    tracker, field, inputs = _problem("cuda", 1, backend=backend)
    field.requires_grad_(False)
    graph = T.TrackingGraph(tracker, field, *inputs)
    for seed in (1, 2, 3):                                  # new frames and a changed map, one graph
        if seed > 1:
            _, field2, inputs = _problem("cuda", seed, backend=backend)
            with torch.no_grad():
                for a, b in zip(field.parameters(), field2.parameters()):
                    a.copy_(b)
        assert graph.fits(field, *inputs)
        eager = copy.deepcopy(field)
        eager.backend = graph.field.backend                  # the kernels the graph captured
        want = tracker.optimise(eager, *inputs)
        got = graph(field, *inputs)
        # passed on an H100 (worst case not recorded): room for the reordered sums of the backward's
        # atomics, ten times tighter than the tracker's own first-replay check (rtol 1e-3 / 1e-2)
        assert torch.allclose(got[0], want[0], rtol=1e-4, atol=1e-6), (got[0], want[0])
        assert torch.allclose(got[1], want[1], rtol=1e-3, atol=1e-6), (got[1], want[1])


@needs_cuda
def test_graph_does_not_fit_a_grown_field():
    tracker, field, inputs = _problem("cuda", 4)
    field.requires_grad_(False)
    graph = T.TrackingGraph(tracker, field, *inputs)
    field.grow([-1.5, -1.0, 0.0], [1.0, 1.0, 2.0])
    assert not graph.fits(field, *inputs)
    assert not graph.fits(graph.field, inputs[0], inputs[1][:10], *inputs[2:])


@needs_cuda
def test_tracker_uses_the_graph_and_falls_back_when_capture_fails(monkeypatch, caplog):
    tracker, field, inputs = _problem("cuda", 5)
    field.requires_grad_(False)
    tracker.run_iterations(field, *inputs)
    assert len(tracker.graphs) == 1 and tracker.graph_error is None
    T_init, dirs, obs_c, obs_d, z = inputs                  # fewer rays: a second graph, same static field
    tracker.run_iterations(field, T_init, dirs[:100], obs_c[:100], obs_d[:100], z[:, :100])
    first, second = tracker.graphs.values()
    assert len(tracker.graphs) == 2 and first.field is second.field
    field.grow([-1.5, -1.0, 0.0], [1.0, 1.0, 2.0])            # a grown field: graphs captured afresh
    tracker.run_iterations(field, *inputs)
    assert len(tracker.graphs) == 1 and next(iter(tracker.graphs.values())).fits(field)

    def broken(*args, **kwargs):
        raise RuntimeError("capture not permitted")

    tracker2, _, _ = _problem("cuda", 5)
    monkeypatch.setattr(T, "TrackingGraph", broken)
    with caplog.at_level(logging.WARNING, logger="plgslam.tracker"):
        out = tracker2.run_iterations(field, *inputs)
    assert "capture not permitted" in tracker2.graph_error and "without CUDA graphs" in caplog.text
    assert math.isfinite(float(out[0]))


@needs_cuda
def test_a_replay_that_disagrees_with_eager_turns_graphs_off(monkeypatch):
    tracker, field, inputs = _problem("cuda", 6)
    field.requires_grad_(False)
    replay = T.TrackingGraph.__call__
    monkeypatch.setattr(T.TrackingGraph, "__call__", lambda self, *a: (replay(self, *a)[0] + 1.0, replay(self, *a)[1]))
    loss, _ = tracker.run_iterations(field, *inputs)
    assert "disagrees with eager" in tracker.graph_error and not tracker.graphs
    want, _ = tracker.optimise(field, *inputs)
    assert torch.allclose(loss, want, rtol=1e-4)               # the eager result was returned


@pytest.mark.slow
def test_tracking_goes_on_while_the_pose_still_moves():
    """A frame 7.7 cm from its prediction: one block of 5 steps of at most ~4 mm cannot get there
    (max_iters 0, the default); with max_iters the tracker runs blocks until the pose settles,
    and ends near the true pose."""
    import numpy as np
    from dataclasses import replace

    from plgslam import SLAM
    from plgslam.datasets import SyntheticScene
    scene = SyntheticScene(width=80, height=60, n_frames=4)
    slam = SLAM(None, scene.intrinsics, overrides=["device=cpu", "mode=sequential", "mapping.first_iters=60",
                                                   "tracking.iters=5", "tracking.lr_trans=4e-3",
                                                   "tracking.use_sdf_losses=true",    # as measured
                                                   "tracking.odometry=false"])        # rendering only
    slam.track(scene[0].rgb, scene[0].depth)                 # maps frame 0 (the world frame)
    gt = scene.gt_poses()
    want = (np.linalg.inv(gt[0]) @ gt[3])[:3, 3]
    rgb, depth = slam.frames.preview(scene[3].rgb, scene[3].depth)
    tracker, errors, blocks = slam.tracker, {}, {}
    for max_iters in (0, 60):
        tracker.cfg = replace(tracker.cfg, max_iters=max_iters)
        before = tracker.blocks
        res = tracker.track(slam.field, rgb.float() / 255, depth, torch.eye(4), slam.max_depth)
        assert not res.failed, res.reason
        errors[max_iters] = float(np.linalg.norm(res.pose[:3, 3].numpy() - want))
        blocks[max_iters] = tracker.blocks - before
    assert blocks[0] == 1 and 1 < blocks[60] < 12
    # measured: 6.1 cm after one block, 1.4 cm after five
    assert errors[60] < 0.4 * errors[0], errors


def _slam_after_frame0(*overrides):
    """A sequential SLAM that has mapped frame 0 of a small synthetic scene, and the scene."""
    from plgslam import SLAM
    from plgslam.datasets import SyntheticScene
    scene = SyntheticScene(width=80, height=60, n_frames=4)
    slam = SLAM(None, scene.intrinsics, overrides=["device=cpu", "mode=sequential", "mapping.first_iters=20",
                                                   "tracking.iters=3", *overrides])
    slam.track(scene[0].rgb, scene[0].depth)
    return slam, scene


def test_odometry_tracks_a_frame_from_the_first_one():
    """Frame 3 is 7.7 cm from frame 0: the odometry (no refinement) gets within 2 mm at 80x60
    (measured 1.05 mm)."""
    import numpy as np
    slam, scene = _slam_after_frame0("tracking.refine_iters=0")
    gt = scene.gt_poses()
    want = np.linalg.inv(gt[0]) @ gt[3]
    rgb, depth = slam.frames.preview(scene[3].rgb, scene[3].depth)
    res = slam.tracker.track(slam.field, rgb.float() / 255, depth, torch.eye(4), slam.max_depth)
    assert not res.failed and not slam.tracker.fallbacks
    assert slam.tracker.odometry_result is not None and not slam.tracker.odometry_result.degenerate
    assert float(np.linalg.norm(res.pose[:3, 3].numpy() - want[:3, 3])) < 2e-3
    assert torch.equal(slam.tracker.reference[1], res.pose)   # 7.7 cm > odometry_keyframe_trans: frame 3 is the new reference
    slam.tracker.cfg = replace(slam.tracker.cfg, refine_iters=2)
    before = slam.tracker.blocks
    res2 = slam.tracker.track(slam.field, rgb.float() / 255, depth, res.pose, slam.max_depth)
    assert not res2.failed and slam.tracker.blocks == before + 1     # one refinement block ran


def test_a_degenerate_odometry_falls_back_to_rendering(caplog):
    """A textureless plane as reference and frame: the odometry is reported degenerate, logged,
    and the frame is tracked by the rendering losses alone (from the prediction)."""
    from plgslam.odometry import Pyramid, vertex_map
    slam, scene = _slam_after_frame0()
    tracker, K = slam.tracker, slam.K
    n = torch.nn.functional.normalize(torch.tensor([0.1, 0.2, -1.0]), dim=0)
    depth = -1.5 / (vertex_map(torch.ones(60, 80), K) @ n)
    grey = torch.full((60, 80, 3), 0.5)
    tracker.reference = (Pyramid.build(grey, depth, K), torch.eye(4))
    with caplog.at_level(logging.INFO, logger="plgslam.tracker"):
        tracker.track(slam.field, grey, depth, torch.eye(4), slam.max_depth)
    assert tracker.odometry_result.degenerate and "degenerate" in tracker.fallbacks[-1][1]
    assert "falls back to rendering-only" in caplog.text


def test_odometry_config_is_validated():
    from plgslam.config import ConfigError
    with pytest.raises(ConfigError, match="odometry_iters"):
        TrackingConfig(odometry_iters=())
    with pytest.raises(ConfigError, match="refine_iters"):
        TrackingConfig(refine_iters=-1)


def test_the_odometry_front_end_tracks_without_a_map():
    """Tracker.track_odometry: frame 0 becomes the keyframe, frame 3 (7.7 cm away) is found to
    2 mm from the identity; a textureless plane falls back to the prediction, marked failed."""
    import numpy as np
    from plgslam.datasets import SyntheticScene
    from plgslam.odometry import vertex_map
    scene = SyntheticScene(width=80, height=60, n_frames=4)
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32)
    cfg = TrackingConfig()
    tracker = T.Tracker(cfg, LossConfig(), RenderConfig(), 0.06, K)
    frame = lambda i: (torch.from_numpy(scene[i].rgb).float() / 255, torch.from_numpy(scene[i].depth).float())  # noqa: E731
    first = tracker.track_odometry(*frame(0), torch.eye(4))
    assert not first.failed and torch.equal(first.pose, torch.eye(4))
    gt = scene.gt_poses()
    want = np.linalg.inv(gt[0]) @ gt[3]
    res = tracker.track_odometry(*frame(3), torch.eye(4))
    assert not res.failed and float(np.linalg.norm(res.pose[:3, 3].numpy() - want[:3, 3])) < 2e-3
    n = torch.nn.functional.normalize(torch.tensor([0.1, 0.2, -1.0]), dim=0)
    plane = -1.5 / (vertex_map(torch.ones(60, 80), K) @ n)
    flat = T.Tracker(cfg, LossConfig(), RenderConfig(), 0.06, K)
    flat.track_odometry(torch.full((60, 80, 3), 0.5), plane, torch.eye(4))
    guess = torch.eye(4)
    guess[0, 3] = 0.01
    res = flat.track_odometry(torch.full((60, 80, 3), 0.5), plane, guess)
    assert res.failed and "degenerate" in res.reason and torch.equal(res.pose, guess)


def test_a_rebased_reference_moves_the_frames_aligned_to_it():
    """Tracker.rebase: the reference frame moved by C (its pose refined) moves what the odometry
    finds for a frame against it by the same C (to 1e-5 in fp32, measured 2e-6)."""
    from plgslam.datasets import SyntheticScene
    from plgslam.geometry import apply_delta
    scene = SyntheticScene(width=80, height=60, n_frames=4)
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32)
    tracker = T.Tracker(TrackingConfig(odometry_keyframe_trans=1.0, odometry_keyframe_rot=1.0), LossConfig(),
                        RenderConfig(), 0.06, K)
    frame = lambda i: (torch.from_numpy(scene[i].rgb).float() / 255, torch.from_numpy(scene[i].depth).float())  # noqa: E731
    tracker.track_odometry(*frame(0), torch.eye(4))
    before = tracker.track_odometry(*frame(2), torch.eye(4)).pose
    C = apply_delta(torch.eye(4), torch.tensor([0.02, -0.01, 0.03, 0.05, 0.02, -0.04]))
    tracker.rebase(C)
    assert torch.allclose(tracker.reference[1], C)
    after = tracker.track_odometry(*frame(2), C).pose
    assert torch.allclose(after, C @ before, atol=1e-5), (after - C @ before).abs().max()


def test_slam_aligns_frames_to_the_refined_pose_of_the_odometry_reference():
    """Sequential SLAM: before each frame the odometry's reference takes the pose that the bundle
    adjustments gave its frame (the trajectory's), not the pose it was tracked at."""
    slam, scene = _slam_after_frame0("mapping.every=1", "mapping.iters=3", "tracking.odometry_keyframe_trans=0.001")
    track_frame, seen = slam.tracker.track_frame, []

    def spy(frame, field, poses):
        f = slam.tracker.reference_frame
        seen.append((f, slam.tracker.reference[1].clone(), slam.trajectory_tensors()[f].clone()))
        return track_frame(frame, field, poses)

    slam.tracker.track_frame = spy
    for i in range(1, 4):
        slam.track(scene[i].rgb, scene[i].depth)
    assert len(seen) == 3 and any(f > 0 for f, _, _ in seen)
    for f, ref, refined in seen:
        assert torch.equal(ref, refined), f


def _odometry_frames(device: str, n: int = 6):
    """The K (3, 3) of a small synthetic scene and its first n frames as (rgb, depth) on ``device``."""
    from plgslam.datasets import SyntheticScene
    scene = SyntheticScene(width=80, height=60, n_frames=n)
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32, device=device)
    frames = [(torch.from_numpy(scene[i].rgb).float().to(device) / 255, torch.from_numpy(scene[i].depth).float().to(device))
              for i in range(n)]
    return K, frames


@needs_cuda
def test_odometry_graph_equals_eager_across_keyframes():
    """With tracking.cuda_graph the pyramid and every Gauss-Newton step replay from one graph:
    the poses equal eager execution's over frames that change the keyframe (the graph's
    reference buffers are refilled, its output pyramid is copied before it becomes a reference)."""
    K, frames = _odometry_frames("cuda")
    eager = T.Tracker(TrackingConfig(cuda_graph=False), LossConfig(), RenderConfig(), 0.06, K)
    graphed = T.Tracker(TrackingConfig(cuda_graph=True), LossConfig(), RenderConfig(), 0.06, K)
    pose_e = pose_g = torch.eye(4, device="cuda")
    refs = set()
    for rgb, depth in frames:
        pose_e = eager.track_odometry(rgb, depth, pose_e).pose
        pose_g = graphed.track_odometry(rgb, depth, pose_g).pose
        refs.add(id(graphed.reference[0]))
        assert torch.allclose(pose_e, pose_g, atol=1e-4)
        assert graphed.reference[0] is not getattr(graphed.odometry_graph, "pyramid", None)
    assert graphed.graph_error is None and graphed.odometry_graph_checked and graphed.captures == 1
    assert len(refs) >= 2 and not graphed.fallbacks


@needs_cuda
def test_a_failed_odometry_capture_runs_eagerly(monkeypatch, caplog):
    K, frames = _odometry_frames("cuda", 2)
    def broken(*a, **k):
        raise RuntimeError("capture refused")
    monkeypatch.setattr(T, "OdometryGraph", broken)
    tracker = T.Tracker(TrackingConfig(cuda_graph=True), LossConfig(), RenderConfig(), 0.06, K)
    tracker.track_odometry(*frames[0], torch.eye(4, device="cuda"))
    with caplog.at_level(logging.WARNING, logger="plgslam.tracker"):
        res = tracker.track_odometry(*frames[1], torch.eye(4, device="cuda"))
    assert not res.failed and "capture refused" in tracker.graph_error and "without CUDA graphs" in caplog.text
