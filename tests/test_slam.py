"""The SLAM system end to end on tiny synthetic sequences (CPU, torch backend, few iterations)."""

import numpy as np
import pytest
import torch

from plgslam import eval as ev
from plgslam.config import ConfigError, load_config
from plgslam.datasets import SyntheticScene
from plgslam.field import TriplaneField
from plgslam.mesh import visible
from plgslam.slam import SLAM
from plgslam.submaps import StreamedBlend

from _common import DEVICES, FAST_SLAM

W, H = 40, 30
FAST = FAST_SLAM                          #: the small, fast configuration of _common


def _cfg(*extra):
    return load_config(None, FAST + list(extra))


def mesh_at_once(slam):
    """Reference for SLAM.mesh: every submap fused at once (not one at a time)."""
    from plgslam.mesh import extract_mesh
    with torch.no_grad():
        f = slam.submaps.fused()
        lo = torch.stack([m.lo for m in f.fields]).min(0).values
        hi = torch.stack([m.hi for m in f.fields]).max(0).values
        tr = slam.cfg.field.truncation
        return extract_mesh(f.sdf, lambda p: f(p)[1], lo, hi, slam.cfg.mesh.voxel,
                            lambda p: visible(f, p, slam.keyframes, tr, slam.cfg.mesh.surface_share, slam.device))


@pytest.fixture(scope="module")
def scene():
    return SyntheticScene(width=W, height=H, n_frames=12)


@pytest.fixture(scope="module")
def run12(scene):
    # 200 first-frame iterations: enough for the SDF to cross zero so that the mesh is not empty
    # (measured: 100 iterations left it positive everywhere for 2 of 4 seeds, 200 gave 596-1475 faces)
    slam = SLAM(_cfg("mapping.first_iters=200"))
    return slam, slam.run(scene)


@pytest.mark.slow
def test_run_returns_finite_rigid_poses(run12, scene):
    slam, res = run12
    assert res.poses.shape == (12, 4, 4) and res.poses.dtype == np.float64
    assert np.isfinite(res.poses).all()
    np.testing.assert_allclose(res.poses[0], np.eye(4), atol=1e-6)          # world = first camera
    R = res.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(res.poses[:, 3], np.broadcast_to([0, 0, 0, 1], (12, 4)), atol=0)
    assert res.timestamps.shape == (12,)
    np.testing.assert_allclose(res.timestamps, [scene[i].timestamp for i in range(12)])
    assert res.gt_poses.shape == (12, 4, 4)
    assert res.tracking_failures == [] and slam.failures == []
    assert len(slam.keyframes) == 3                                           # frames 0, 4, 8
    np.testing.assert_array_equal(slam.trajectory(), res.poses)


@pytest.mark.slow
def test_run_ate_bound(run12):
    _, res = run12
    a = ev.ate(res.poses, res.gt_poses)
    # Measured rmse 1.1-2.0 cm (max 1.8-3.3 cm) over seeds 0-3 on this 28 cm path. A camera that
    # never moves scores 8.8 cm here (computed below), so 4 cm is 2x the worst measured and half of that.
    static = ev.ate(np.broadcast_to(np.eye(4), res.gt_poses.shape).copy(), res.gt_poses)["rmse_cm"]
    assert static > 7.0
    assert a["rmse_cm"] < 4.0 and a["rmse_cm"] < 0.5 * static, (a["rmse_cm"], static)
    assert a["max_cm"] < 8.0


@pytest.mark.slow
def test_mapping_phases_are_timed(run12):
    slam, _ = run12
    calls = {k: c for k, (_, c) in slam.phases.items()}
    assert calls["local_ba"] == 3 and calls["keyframe"] == 3 and calls["window"] == 3   # frames 0, 4, 8
    assert calls.get("grow", 0) + calls["grow_check"] == 11                            # every frame after the first
    assert sum(t for t, _ in slam.phases.values()) <= slam.timings["map"]


@pytest.mark.slow
def test_run_mesh_not_empty(run12):
    slam, res = run12
    mesh = res.mesh
    assert len(mesh.faces) > 50 and len(mesh.vertices) > 0
    assert np.isfinite(mesh.vertices).all()
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    f = slam.field
    lo, hi = f.lo.numpy(), f.hi.numpy()
    assert (mesh.vertices >= lo - 1e-4).all() and (mesh.vertices <= hi + 1e-4).all()


@pytest.mark.slow
def test_mesh_space_is_where_a_surface_was_seen_not_free_space_rays_crossed(run12):
    slam, _ = run12
    kf, tr = slam.keyframes, slam.cfg.field.truncation
    _, depth = kf.image(0)
    v, u = torch.meshgrid(torch.arange(4, H - 4, 4), torch.arange(4, W - 4, 4), indexing="ij")
    d = depth[v, u].flatten()
    rays = torch.stack([(u.flatten() - slam.K[0, 2]) / slam.K[0, 0], (v.flatten() - slam.K[1, 2]) / slam.K[1, 1],
                        torch.ones_like(d)], -1)
    near = d > 1.5                                            # halfway is then > 0.75 m from the surface
    surface = rays[near] * d[near, None]
    free = rays[near] * (0.5 * d[near, None])                 # on the ray, halfway to the surface
    T = kf.poses[0]
    surface, free = surface @ T[:3, :3].T + T[:3, 3], free @ T[:3, :3].T + T[:3, 3]
    fused = slam.submaps.fused()
    assert near.sum() > 10 and fused.is_observed(free).float().mean() > 0.9      # rays crossed it
    share = slam.cfg.mesh.surface_share
    seen = lambda p, share: visible(fused, p, slam.keyframes, tr, share, slam.device).float().mean()  # noqa: E731
    assert seen(surface, share) > 0.9 and seen(free, share) < 0.1                  # seen as free space only
    assert seen(free, 0.0) > 0.9                                # the rule before: observed space counted
    with pytest.raises(ConfigError, match="mesh.surface_share"):
        load_config(None, ["mesh.surface_share=1.5"])


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_the_odometry_runs_on_the_configured_backend(scene, backend):
    intr = scene.intrinsics
    slam = SLAM(_cfg(f"backend={backend}"), (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height))
    assert slam.tracker.odometry_params().backend == backend


def test_streaming_track_returns_poses(scene):
    intr = scene.intrinsics
    slam = SLAM(_cfg(), (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height))
    assert slam.trajectory().shape == (0, 4, 4) and len(slam.mesh().faces) == 0 and slam.field is None
    poses = []
    for i in range(3):
        f = scene[i]
        T = slam.track(f.rgb, f.depth, timestamp=f.timestamp)
        assert isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype == np.float64
        assert np.isfinite(T).all()
        poses.append(T)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    assert slam.trajectory().shape == (3, 4, 4) and slam.field is not None
    assert slam.timestamps == [scene[i].timestamp for i in range(3)]


def test_track_needs_intrinsics(scene):
    slam = SLAM(_cfg())
    f = scene[0]
    with pytest.raises(RuntimeError, match="intrinsics"):
        slam.track(f.rgb, f.depth)
    with pytest.raises(ValueError, match="intrinsics"):
        SLAM(_cfg(), (1.0, 1.0, 0.5, 0.5, 2))


@pytest.mark.parametrize("which, make, name", [
    ("rgb", lambda f: f.rgb.astype(np.float32) / 255, "rgb"),                 # float colour
    ("rgb", lambda f: f.rgb[:, :, :1], "rgb"),                                # one channel
    ("rgb", lambda f: f.rgb[:-1], "rgb"),                                     # wrong height
    ("rgb", lambda f: f.rgb.transpose(1, 0, 2), "rgb"),                       # transposed
    ("depth", lambda f: f.depth[:, :-1], "depth"),                            # wrong width
    ("depth", lambda f: f.depth[..., None], "depth"),                         # (H, W, 1)
])
def test_track_rejects_bad_input(scene, which, make, name):
    slam = SLAM(_cfg(), scene.intrinsics)
    f = scene[0]
    rgb, depth = (make(f), f.depth) if which == "rgb" else (f.rgb, make(f))
    with pytest.raises(ValueError, match=name):
        slam.track(rgb, depth)
    assert slam.trajectory().shape == (0, 4, 4)                               # nothing was processed


def test_track_rejects_integer_depth(scene):
    slam = SLAM(_cfg("mapping.first_iters=1"), scene.intrinsics)
    f = scene[0]
    with pytest.raises(ValueError, match="depth"):
        slam.track(f.rgb, (f.depth * 1000).astype(np.uint16))


@pytest.mark.slow
def test_first_frame_without_depth_raises_single_map(scene):
    slam = SLAM(_cfg("submaps.enabled=false"), scene.intrinsics)
    f = scene[0]
    with pytest.raises(ValueError, match="no valid depth"):
        slam.track(f.rgb, np.zeros_like(f.depth))
    with pytest.raises(ValueError, match="no valid depth"):
        slam.track(f.rgb, np.full_like(f.depth, np.nan))                       # NaN is missing too
    # the failed frame left no state behind: a good frame starts the run normally
    T = slam.track(f.rgb, f.depth)
    np.testing.assert_allclose(T, np.eye(4), atol=1e-6)
    assert slam.trajectory().shape == (1, 4, 4)


def test_first_frame_without_depth_raises_default(scene):
    slam = SLAM(_cfg("mapping.first_iters=1"), scene.intrinsics)
    f = scene[0]
    with pytest.raises(ValueError, match="no valid depth"):
        slam.track(f.rgb, np.zeros_like(f.depth))


@pytest.mark.slow
def test_single_growing_map_path(scene):
    slam = SLAM(_cfg("submaps.enabled=false"))
    res = slam.run(scene, max_frames=6)
    assert res.poses.shape == (6, 4, 4) and np.isfinite(res.poses).all()
    assert len(slam.submaps) == 1 and slam.events == [(0, "allocated", 0)]
    # the one map covers every frame's observed points (it grows with the scene)
    f = slam.field
    K = slam.K
    for i in range(6):
        d = torch.from_numpy(scene[i].depth)
        ys, xs = torch.nonzero(d > 0, as_tuple=True)
        pc = torch.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], torch.ones_like(d[ys, xs])], -1) \
            * d[ys, xs][:, None]
        T = torch.from_numpy(res.poses[i]).float()
        pw = pc @ T[:3, :3].T + T[:3, 3]
        assert f.contains(pw).float().mean() > 0.99
    assert ev.ate(res.poses, res.gt_poses)["rmse_cm"] < 6.0    # measured 3.6 cm at 12 frames, first_iters=30


@pytest.mark.slow
def test_submap_switching_runs_global_ba(scene):
    # a 4 cm core with 1 cm hysteresis: the camera (2.5 cm/frame, up to 1.5 cm along one
    # axis) leaves it at frames 3 and 5 (switching is per axis: 3 cm from the core's centre)
    slam = SLAM(_cfg("submaps.size=0.04", "submaps.hysteresis=0.01", "submaps.margin=2.0"))
    res = slam.run(scene, max_frames=7)
    assert np.isfinite(res.poses).all()
    allocated = [e for e in slam.events if e[1] == "allocated"]
    assert len(allocated) >= 2 and len(slam.submaps) == len(allocated)
    assert len({k.submap for k in slam.keyframes.frames}) >= 2
    assert slam.timings["global_ba"] > 0                       # a switch with > 2 keyframes triggers global BA
    # frozen submaps live on the host; the active one on the device (here both cpu)
    assert all(s.field.features.device.type == "cpu" for s in slam.submaps.submaps)
    assert len(res.mesh.vertices) == 0 or np.isfinite(res.mesh.vertices).all()


@pytest.mark.slow
def test_shared_window_draws_overlap_keyframes_of_other_submaps_and_keeps_their_poses(scene, monkeypatch):
    slam = SLAM(_cfg("submaps.size=0.04", "submaps.hysteresis=0.01", "submaps.margin=2.0",
                     "submaps.shared_window=true"), scene.intrinsics)
    calls, run = [], slam.mapper.run

    def recording(field, *a, fixed_kfs=(), **k):
        window, before = a[4], slam.keyframes.poses.clone()
        out = run(field, *a, fixed_kfs=fixed_kfs, **k)
        calls.append((window, set(fixed_kfs), before, slam.keyframes.poses.clone(), slam.submaps.active))
        return out
    monkeypatch.setattr(slam.mapper, "run", recording)
    res = slam.run(scene, max_frames=7)
    assert len(slam.submaps) >= 2 and np.isfinite(res.poses).all()
    mixed = [c for c in calls if set(c[0]) & c[1]]
    assert mixed, "no local BA drew a keyframe of another submap"
    for window, fixed, before, after, active in mixed:
        assert all(slam.keyframes.frames[k].submap != active for k in fixed)
        for k in fixed & set(window):
            torch.testing.assert_close(after[k], before[k], rtol=0, atol=0)      # held fixed


def _short_run(seed, frames=5):
    slam = SLAM(_cfg(f"seed={seed}", "mapping.first_iters=10"))
    return slam.run(SyntheticScene(width=W, height=H, n_frames=frames)).poses


def test_deterministic_on_cpu_one_thread(one_thread):
    a, b = _short_run(3), _short_run(3)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a[-1, :3, 3]).sum() > 0.01                   # it moved: the comparison is not vacuous
    c = _short_run(4, frames=3)
    assert not np.array_equal(a[:3], c)                        # the seed matters


def test_deterministic_on_cpu_default_threads():
    runs = [_short_run(3, frames=4) for _ in range(3)]
    for r in runs[1:]:
        np.testing.assert_array_equal(runs[0], r)


def test_dtype_option_is_used_or_rejected(scene):
    try:
        slam = SLAM(_cfg("dtype=float64", "mapping.first_iters=1"), scene.intrinsics)
    except ValueError:
        return
    f = scene[0]
    slam.track(f.rgb, f.depth)
    assert slam.field.features.dtype == torch.float64


def test_config_sources(tmp_path, scene):
    p = tmp_path / "c.yaml"
    p.write_text("tracking:\n  iters: 2\n")
    s = SLAM(str(p), overrides=["seed=5"])
    assert s.cfg.tracking.iters == 2 and s.cfg.seed == 5
    s2 = SLAM(_cfg(), overrides=["tracking.iters=1"])
    assert s2.cfg.tracking.iters == 1 and s2.cfg.mapping.first_iters == 20
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="no CUDA"):
            SLAM(_cfg("device=cuda"))


def test_growth_slack_extends_only_the_sides_that_grow():
    slam = SLAM(None, overrides=["device=cpu", "mapping.grow_slack=0.5"])
    f = TriplaneField(torch.zeros(3), torch.full((3,), 2.4), slam.cfg.field, "torch")
    lo, hi = slam.submaps.grow_box(f, torch.tensor([0.5, -0.1, 0.2], dtype=torch.float64),
                              torch.tensor([2.0, 2.0, 2.6], dtype=torch.float64), None, None)
    assert lo.tolist() == [0.5, -0.6, 0.2] and hi.tolist() == [2.0, 2.0, 3.1]
    lo, hi = slam.submaps.grow_box(f, lo, hi, 2.0, torch.full((3,), 1.2, dtype=torch.float64))   # within reach
    assert lo.tolist() == pytest.approx([0.5, -0.8, 0.2]) and hi.tolist() == pytest.approx([2.0, 2.0, 3.2])
    with pytest.raises(ConfigError, match="grow_slack"):
        load_config(None, ["mapping.grow_slack=-1"])


def test_warmup_frames_track_longer_without_the_sdf_terms(scene, monkeypatch):
    from plgslam.tracker import Tracker
    seen, track = [], Tracker.track

    def spy(self, *args, **kwargs):
        seen.append((self.cfg.iters, self.cfg.use_sdf_losses))
        return track(self, *args, **kwargs)
    monkeypatch.setattr(Tracker, "track", spy)
    slam = SLAM(_cfg("tracking.warmup_frames=3", "tracking.warmup_iters=7", "tracking.use_sdf_losses=true"))
    slam.run(scene, max_frames=5)
    assert seen == [(7, False), (7, False), (5, True), (5, True)]     # frame 0 starts the map
    assert slam.tracker.cfg == slam.cfg.tracking


def _surface_sdf(slam) -> float:
    """Mean |SDF| (truncation units) of the active map at the keyframes' observed surface points."""
    from plgslam.keyframes import backproject
    pts = torch.cat([backproject(slam.keyframes.image(k)[1], slam.K, slam.keyframes.poses[k], 2000,
                                 torch.Generator().manual_seed(k)) for k in range(len(slam.keyframes))])
    with torch.no_grad():
        return float(slam.field.sdf(pts).abs().mean())


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sequential", "threaded"])
def test_finish_runs_final_global_ba_once(scene, mode):
    slam = SLAM(_cfg("submaps.enabled=false", "mapping.keyframe_every=2", f"mode={mode}",
                     "global_ba.final_rounds=8", "global_ba.iters=10"), scene.intrinsics)
    for i in range(8):                                                     # 4 keyframes: no global BA yet
        slam.track(scene[i].rgb, scene[i].depth)
    slam.flush()
    before, kf0 = _surface_sdf(slam), slam.keyframes.poses[0].clone()
    poses = slam.keyframes.poses.clone()
    slam.finish()
    after = _surface_sdf(slam)
    # measured, seeds 0 / 1: 0.27 -> 0.15 / 0.18 sequential, 0.26 -> 0.17 / 0.18 threaded (8 rounds of 10
    # iterations; a fresh Adam's first ~20 steps raise it to 0.35 before it falls)
    assert after < 0.8 * before, (before, after)
    torch.testing.assert_close(slam.keyframes.poses[0], kf0)              # the first keyframe stays fixed
    assert not torch.equal(slam.keyframes.poses[1:], poses[1:])           # the others are refined
    np.testing.assert_allclose(slam.trajectory()[-1], (slam.keyframes.poses[slam.refs[-1][0]] @ slam.refs[-1][1]).numpy(),
                               atol=1e-6)                                  # the trajectory follows them
    assert slam.timings["final_ba"] > 0
    state = [p.clone() for p in slam.field.parameters()]
    slam.finish()                                                          # no new frame: nothing to do
    assert all(torch.equal(a, b) for a, b in zip(state, slam.field.parameters()))
    slam.track(scene[8].rgb, scene[8].depth)                               # streaming goes on after it
    slam.close()


@pytest.mark.slow
def test_finish_does_nothing_without_global_ba(scene):
    slam = SLAM(_cfg("submaps.enabled=false", "global_ba.enabled=false", "global_ba.final_rounds=4"), scene.intrinsics)
    for i in range(6):
        slam.track(scene[i].rgb, scene[i].depth)
    state = [p.clone() for p in slam.field.parameters()]
    slam.finish()
    assert all(torch.equal(a, b) for a, b in zip(state, slam.field.parameters()))
    assert "final_ba" not in slam.timings


@pytest.mark.slow
def test_final_mapping_trains_the_active_map_with_the_poses_fixed(scene):
    slam = SLAM(_cfg("submaps.enabled=false", "mapping.keyframe_every=2", "global_ba.final_rounds=1",
                     "global_ba.iters=0", "mapping.final_iters=60"), scene.intrinsics)
    for i in range(8):
        slam.track(scene[i].rgb, scene[i].depth)
    slam.flush()
    state, poses = [p.detach().clone() for p in slam.field.parameters()], slam.keyframes.poses.clone()
    slam.finish()
    # on this 8-frame scene the extra iterations do not lower the surface error reliably (mean |SDF| at the
    # keyframes' points, seed 0 here: 0.27 -> 0.35; 100 iterations at mapping.iters=10, seeds 0-2: 0.28 -> 0.32,
    # 0.25 -> 0.27, 0.30 -> 0.20), so only what it does is checked
    assert not all(torch.equal(a, b) for a, b in zip(state, slam.field.parameters()))   # the map trained
    torch.testing.assert_close(slam.keyframes.poses, poses)                # poses fixed (no BA iterations)
    slam.close()


def test_final_rounds_must_not_be_negative():
    with pytest.raises(ConfigError, match="final_rounds"):
        load_config(None, ["global_ba.final_rounds=-1"])


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_meshing_several_submaps_one_at_a_time_gives_the_fused_mesh(scene, tmp_path, monkeypatch, device):
    # the switching run of the test below, with spill: meshing reads each frozen submap back once
    # per pass and holds at most one of them; the mesh is the all-at-once fusion's
    small = ["submaps.size=0.04", "submaps.hysteresis=0.01", "submaps.margin=2.0"]
    slam = SLAM(_cfg(*small, "submaps.spill=true", f"submaps.spill_dir={tmp_path}", f"device={device}"))
    slam.run(scene, max_frames=7)
    sm = slam.submaps
    assert len(sm) >= 3
    held, walk = [], StreamedBlend.each_submap

    def counting(self):
        for out in walk(self):
            held.append(sum(s.in_memory and i != sm.active for i, s in enumerate(sm.submaps)))
            yield out
    monkeypatch.setattr(StreamedBlend, "each_submap", counting)
    mesh = slam.mesh()
    assert len(mesh.faces) > 0 and held and max(held) == 1
    ref = mesh_at_once(slam)                                 # the fusion of every submap at once
    assert np.array_equal(mesh.faces, ref.faces)
    np.testing.assert_allclose(mesh.vertices, ref.vertices, atol=1e-5)   # rounding (see test_submaps)


@pytest.mark.slow
def test_spilling_frozen_submaps_changes_where_they_live_not_the_run(scene, tmp_path):
    # the switching run of test_submap_switching_runs_global_ba (submaps re-activated, global BA
    # training frozen ones), once with the frozen submaps in host memory and once in files
    small = ["submaps.size=0.04", "submaps.hysteresis=0.01", "submaps.margin=2.0"]
    runs = {}
    for spill in (False, True):
        slam = SLAM(_cfg(*small, f"submaps.spill={str(spill).lower()}", f"submaps.spill_dir={tmp_path}"))
        runs[spill] = slam, slam.run(scene, max_frames=7)
    (a, ra), (b, rb) = runs[False], runs[True]
    assert len(b.submaps) >= 2 and b.submaps.spilled >= len(b.submaps) - 1
    assert all(s.in_memory == (i == b.submaps.active) for i, s in enumerate(b.submaps.submaps))
    assert np.array_equal(ra.poses, rb.poses) and a.events == b.events
    assert torch.equal(a.keyframes.poses, b.keyframes.poses)
    assert np.array_equal(ra.mesh.vertices, rb.mesh.vertices)
    sa, sb = a.submaps.state_dict()["submaps"], b.submaps.state_dict()["submaps"]
    assert [s["cells"] for s in sa] == [s["cells"] for s in sb]
    assert all(torch.equal(x["state"][k], y["state"][k]) for x, y in zip(sa, sb) for k in x["state"])
    b.save(tmp_path / "ckpt.pt")              # the spilled submaps are copied in from their files, not read back
    assert all(s.in_memory == (i == b.submaps.active) for i, s in enumerate(b.submaps.submaps))
    c = SLAM.load(tmp_path / "ckpt.pt")
    assert len(c.submaps) == len(b.submaps)
    assert all(s.in_memory == (i == c.submaps.active) for i, s in enumerate(c.submaps.submaps))
    assert all(torch.equal(c.submaps.submaps[i].field.features, a.submaps.submaps[i].field.features)
               for i in range(len(a.submaps)))
