"""A BA iteration's inputs and step (plgslam.ba_step): rays drawn ahead, padded matches, and on
CUDA the captured step against eager execution, its reuse, recapture and fallback."""
import copy
import logging

import numpy as np
import pytest
import torch

from plgslam import ba_step
from plgslam.ba_step import BAInputs, draw_rays
from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.field import TriplaneField
from plgslam.graphs import graph_backend
from plgslam.keyframes import FrameBatch, KeyframeDatabase, backproject
from plgslam.losses import packed_reprojection_loss
from plgslam.mapper import Mapper
from plgslam.render import sample_depths

from _common import seeded

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
H, W = 24, 32
CFG = ["backend=auto", "field.channels=4", "field.geo_voxels=[0.24,0.12]", "field.app_voxels=[0.24,0.12]",
       "render.n_stratified=8", "render.n_surface=4", "mapping.pixels=200"]


def test_rays_drawn_ahead_are_iterations_of_their_own():
    g = seeded(0)
    batch = FrameBatch(torch.rand(3, H, W, 3, generator=g), torch.rand(3, H, W, generator=g) + 0.5)
    cfg = load_config(None, CFG).render
    rays = list(draw_rays(batch, 7, 20, seeded(1), lambda d, s: sample_depths(d, cfg, seed=s), 5))
    assert len(rays) == 20                                   # a block of 16, then 4
    for r in rays:
        torch.testing.assert_close(r.which, torch.arange(7) * 3 // 7, rtol=0, atol=0)
        x, y = r.uv[:, 0].long(), r.uv[:, 1].long()
        torch.testing.assert_close(r.col, batch.rgb[r.which, y, x], rtol=0, atol=0)
        torch.testing.assert_close(r.dep, batch.depth[r.which, y, x], rtol=0, atol=0)
        assert r.z.shape == (7, 12) and bool((r.z.diff(dim=-1) >= 0).all())
    assert not torch.equal(rays[0].uv, rays[1].uv) and not torch.equal(rays[15].z, rays[16].z)


def test_padded_matches_give_the_same_reprojection_loss_and_gradient():
    g = seeded(2)
    m = 37
    packed = (torch.randint(0, 3, (m,), generator=g), torch.randint(0, 3, (m,), generator=g),
              torch.rand(m, 3, generator=g) + 1, torch.rand(m, 2, generator=g) * 30)
    K = torch.tensor([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, :3, 3] = torch.rand(3, 3, generator=g) * 0.1
    batch = FrameBatch(torch.zeros(3, H, W, 3), torch.zeros(3, H, W))
    rays = next(draw_rays(batch, 6, 1, seeded(3), lambda d, s: d[:, None].repeat(1, 2), 0))
    inp = BAInputs.make(batch, poses, torch.ones(3, 1), packed, rays, poses=True, pad=True)
    assert inp.matches[0].shape == (64,) and float(inp.weight.sum()) == m
    a, b = poses.clone().requires_grad_(True), poses.clone().requires_grad_(True)
    want = packed_reprojection_loss(packed, a, K)
    got = packed_reprojection_loss(inp.matches, b, K, inp.weight)
    torch.testing.assert_close(got, want)
    want.backward()
    got.backward()
    torch.testing.assert_close(b.grad, a.grad)


def test_loaded_inputs_copy_values_and_restart_the_pose_update():
    g = seeded(4)
    batch = FrameBatch(torch.rand(2, H, W, 3, generator=g), torch.rand(2, H, W, generator=g))
    rays = next(draw_rays(batch, 4, 1, seeded(5), lambda d, s: d[:, None], 0))
    a = BAInputs.make(batch, torch.eye(4).repeat(2, 1, 1), torch.ones(2, 1), None, rays, poses=True, pad=True)
    static = a.static_copy()
    with torch.no_grad():
        static.delta += 1
    b = BAInputs.make(FrameBatch(batch.rgb * 0.5, batch.depth + 1), torch.eye(4).repeat(2, 1, 1) * 2,
                      torch.zeros(2, 1), None, rays, poses=True, pad=True)
    assert static.key() == b.key()
    static.load(b)
    for name in ("rgb", "depth", "base", "free"):
        assert torch.equal(getattr(static, name), getattr(b, name)) and getattr(static, name) is not getattr(b, name)
    assert float(static.delta.abs().max()) == 0 and static.delta.requires_grad


# ---- the captured step on CUDA --------------------------------------------------------------

def _cuda_setup(graph: bool, seed: int = 0):
    cfg = load_config(None, CFG + ["device=cuda", f"mapping.cuda_graph={str(graph).lower()}"])
    ds = SyntheticScene(width=W, height=H, n_frames=5)
    K = torch.tensor(ds.intrinsics.K, dtype=torch.float32, device="cuda")
    kfs = KeyframeDatabase(K, H, W, "cuda")
    for i in (0, 2, 4):
        f = ds[i]
        kfs.add(f.index, torch.from_numpy(f.rgb).cuda(), torch.from_numpy(f.depth).cuda(),
                torch.from_numpy(f.pose).float().cuda())
    d0 = torch.from_numpy(ds[0].depth).cuda()
    pts = backproject(d0, K, kfs.poses[0], 2000, seeded(seed))
    field = TriplaneField(pts.min(0).values.cpu() - 0.5, pts.max(0).values.cpu() + 0.5, cfg.field, "auto",
                          generator=seeded(seed)).cuda()
    mapper = Mapper(cfg.mapping, cfg.loss, cfg.render, cfg.field.truncation, kfs, cfg.global_ba, seed=seed)
    return field, mapper, kfs, float(np.max(ds[4].depth)) * 1.1


def _local_ba(field, mapper, kfs, max_depth, iters=4):
    rgb, depth = kfs.image(2)
    return mapper.run(field, rgb, depth, kfs.poses[2].clone(), iters, [0, 1], max_depth, optimize_poses=True,
                      current_kf=2)


@needs_cuda
def test_captured_ba_step_equals_eager_and_is_reused():
    field, mapper, kfs, max_depth = _cuda_setup(graph=True)
    e_field, e_mapper, e_kfs, _ = _cuda_setup(graph=False)
    e_field.load_state_dict(field.state_dict())
    field.backend = e_field.backend = graph_backend("auto")     # the kernels a graph captures, on both
    start = [p.detach().clone() for p in field.parameters()]
    T = _local_ba(field, mapper, kfs, max_depth)
    T_eager = _local_ba(e_field, e_mapper, e_kfs, max_depth)
    assert mapper.captures == 1 and mapper.graph_error is None and e_mapper.captures == 0
    for p, q, p0 in zip(field.parameters(), e_field.parameters(), start):
        # the backward's atomics sum in another order, and Adam turns a near-cancelling gradient
        # into a full step either way: compared on average, against how far the 4 steps moved
        assert float((p - q).abs().mean()) <= 0.05 * float((p - p0).abs().mean()) + 1e-7
    T0 = kfs.poses[2]                                             # the current frame is not written back
    assert float((T - T_eager).abs().max()) <= 0.25 * float((T_eager - T0).abs().max()) + 1e-6
    _local_ba(field, mapper, kfs, max_depth)                  # same shapes: the graph replays again
    assert mapper.captures == 1
    field.grow(field.lo.double() - 0.3, field.hi.double())    # new planes: captured afresh
    mapper.carry_over(field)
    _local_ba(field, mapper, kfs, max_depth)
    assert mapper.captures == 2 and all(torch.isfinite(p).all() for p in field.parameters())
    mapper.forget(field)
    assert not mapper.ba_steps


@needs_cuda
def test_global_ba_runs_captured():
    field, mapper, kfs, max_depth = _cuda_setup(graph=True)
    poses = kfs.poses.clone()
    ids = mapper.global_ba({0: field}, max_depth, ids=[0, 1, 2])
    assert mapper.captures == 1 and mapper.graph_error is None and ids == [0, 1, 2]
    assert torch.equal(kfs.poses[0], poses[0]) and not torch.equal(kfs.poses[1:], poses[1:])
    assert all(torch.isfinite(p).all() for p in field.parameters())


@needs_cuda
def test_failed_capture_or_mismatch_turns_ba_graphs_off(monkeypatch, caplog):
    field, mapper, kfs, max_depth = _cuda_setup(graph=True)
    start = copy.deepcopy(field.state_dict())
    real = ba_step.capture
    monkeypatch.setattr(ba_step, "capture", lambda fn, stream, warmup: (lambda g, out: (g, out + 1e3))(*real(fn, stream, warmup)))
    with caplog.at_level(logging.WARNING, logger="plgslam.mapper"):
        _local_ba(field, mapper, kfs, max_depth)
    assert "eager execution" in mapper.graph_error and "without CUDA graphs" in caplog.text
    assert not mapper.ba_steps and all(torch.isfinite(p).all() for p in field.parameters())
    assert any(not torch.equal(p, start[k]) for k, p in field.state_dict().items() if k == "features")

    field2, mapper2, kfs2, _ = _cuda_setup(graph=True)

    def broken(*args, **kwargs):
        raise RuntimeError("capture not permitted")

    monkeypatch.setattr(ba_step, "capture", broken)
    _local_ba(field2, mapper2, kfs2, max_depth)
    assert "capture not permitted" in mapper2.graph_error and mapper2.captures == 0
