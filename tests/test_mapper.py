"""Mapper internals: batched bilinear sampling, packed reprojection, the finiteness guard."""
import numpy as np
import pytest
import torch

from plgslam import ops
from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.field import TriplaneField
from plgslam.keyframes import KeyframeDatabase, backproject
from plgslam.losses import bilinear, pack_matches, packed_reprojection_loss, reprojection_loss
from plgslam.mapper import Mapper

from _common import seeded

H, W = 24, 32
CFG = ["device=cpu", "backend=torch", "field.channels=4", "field.geo_voxels=[0.24,0.12]",
       "field.app_voxels=[0.24,0.12]", "render.n_stratified=8", "render.n_surface=4", "mapping.pixels=200"]


def test_batched_bilinear_equals_grid_sample():
    g = seeded(0)
    imgs = torch.rand(3, H, W, 2, generator=g, dtype=torch.float64)
    uv = torch.rand(500, 2, generator=g, dtype=torch.float64) * torch.tensor([W - 1, H - 1], dtype=torch.float64)
    uv[:3] = torch.tensor([[0.0, 0.0], [W - 1, H - 1], [W - 1, 0.0]], dtype=torch.float64)   # corners
    slot = torch.randint(0, 3, (500,), generator=g)
    got = bilinear(imgs, uv, slot)
    for s in range(3):
        m = slot == s
        grid = torch.stack([uv[m, 0] / (W - 1) * 2 - 1, uv[m, 1] / (H - 1) * 2 - 1], -1).view(1, 1, -1, 2)
        want = torch.nn.functional.grid_sample(imgs[s].permute(2, 0, 1)[None], grid, align_corners=True)[0, :, 0].t()
        torch.testing.assert_close(got[m], want, rtol=0, atol=1e-12)
    inner = uv[3:].clone().requires_grad_(True)          # the clamp at the corners has a kink
    torch.autograd.gradcheck(lambda q: bilinear(imgs, q, slot[3:]), (inner,))


def test_packed_reprojection_equals_pairwise():
    g = seeded(1)
    matches = {(0, 1): (torch.rand(5, 3, generator=g) + 1, torch.rand(5, 2, generator=g) * 30),
               (1, 2): (torch.rand(4, 3, generator=g) + 1, torch.rand(4, 2, generator=g) * 30),
               (0, 2): None, (2, 7): (torch.rand(3, 3, generator=g), torch.rand(3, 2, generator=g))}
    slot_of = {0: 2, 1: 0, 2: 1}
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, :3, 3] = torch.rand(3, 3, generator=g) * 0.1
    K = torch.tensor([[30.0, 0, 16], [0, 30, 12], [0, 0, 1]])
    sa, sb, P, uv = pack_matches(matches, slot_of, "cpu")
    assert sa.tolist() == [2] * 5 + [0] * 4 and sb.tolist() == [0] * 5 + [1] * 4 and P.shape == (9, 3)
    want = []
    for (a, b), m in matches.items():
        if m is None or b == 7:
            continue
        Ta, Tb = poses[slot_of[a]], poses[slot_of[b]]
        xw = m[0] @ Ta[:3, :3].T + Ta[:3, 3]
        xc = (xw - Tb[:3, 3]) @ Tb[:3, :3]
        proj = torch.stack([30 * xc[:, 0] / xc[:, 2] + 16, 30 * xc[:, 1] / xc[:, 2] + 12], -1)
        want.append(torch.nn.functional.huber_loss(proj, m[1], delta=3.0, reduction="none").sum(-1))
    torch.testing.assert_close(packed_reprojection_loss((sa, sb, P, uv), poses, K), torch.cat(want).mean())
    torch.testing.assert_close(reprojection_loss(matches, slot_of, poses, K), torch.cat(want).mean())
    assert pack_matches({(0, 1): None}, slot_of, "cpu") is None


def test_trusted_inputs_skips_only_value_checks():
    layout = ops.PlaneLayout.from_box([1.0, 1.0, 1.0], [0.5], channels=2)
    feats = layout.init_features()
    bad = torch.full((4, 3), float("nan"))
    with pytest.raises(ValueError, match="points contains NaN"):
        ops.triplane_sample(bad, feats, layout, backend="torch")
    with ops.trusted_inputs():
        assert ops.triplane_sample(bad, feats, layout, backend="torch").shape == (4, 2)
        with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
            ops.triplane_sample(torch.zeros(4, 2), feats, layout, backend="torch")
    with pytest.raises(ValueError, match="points contains NaN"):       # restored on exit
        ops.triplane_sample(bad, feats, layout, backend="torch")


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(None, CFG)
    ds = SyntheticScene(width=W, height=H, n_frames=4)
    K = torch.tensor(ds.intrinsics.K, dtype=torch.float32)
    kfs, gen = KeyframeDatabase(K, H, W, "cpu"), seeded(0)
    frames = [ds[0], ds[2]]
    for f in frames:
        kfs.add(f.index, torch.from_numpy(f.rgb), torch.from_numpy(f.depth), torch.from_numpy(f.pose).float())
    pts = backproject(torch.from_numpy(frames[0].depth), K, torch.from_numpy(frames[0].pose).float(), 2000, gen)
    field = TriplaneField(pts.min(0).values - 0.5, pts.max(0).values + 0.5, cfg.field, "torch", generator=gen)
    mapper = Mapper(cfg.mapping, cfg.loss, cfg.render, cfg.field.truncation, kfs, cfg.global_ba)
    return field, mapper, kfs, float(np.max(frames[1].depth)) * 1.1


def test_non_finite_mapping_loss_restores_the_map_and_poses(setup, monkeypatch):
    field, mapper, kfs, max_depth = setup
    rgb, depth = kfs.image(1)
    T = kfs.poses[1].clone()
    mapper.run(field, rgb, depth, T, 3, [0], max_depth)                 # a finite call moves the map
    before = [p.detach().clone() for p in field.parameters()]
    poses = kfs.poses.clone()
    import plgslam.field as field_module
    real = field_module.decode
    monkeypatch.setattr(field_module, "decode", lambda decoder, parts: real(decoder, parts) * float("nan"))
    out = mapper.run(field, rgb, depth, T, 3, [0], max_depth)
    monkeypatch.undo()
    assert mapper.recoveries == 1
    for p, q in zip(field.parameters(), before):
        assert torch.equal(p, q)
    assert torch.equal(kfs.poses, poses) and torch.equal(out, T)
    assert all(k[0] != id(field) for k in mapper.optimizers)            # the poisoned Adam state is gone
    mapper.run(field, rgb, depth, T, 3, [0], max_depth)                 # and mapping goes on
    assert all(torch.isfinite(p).all() for p in field.parameters())


def test_adam_state_carries_over_a_growth(setup):
    field0, mapper, kfs, max_depth = setup
    field = TriplaneField(field0.lo.double(), field0.hi.double(), field0.cfg, "torch", generator=seeded(1))
    rgb, depth = kfs.image(1)
    mapper.run(field, rgb, depth, kfs.poses[1].clone(), 3, [0], max_depth)
    opt = mapper.optimizer_for(field)
    st = {k: {n: (v.clone() if torch.is_tensor(v) else v) for n, v in opt.state[p].items()}
          for k, p in (("features", field.features), ("decoder", next(field.geo_decoder.parameters())))}
    old_cells = field.cells
    assert field.grow(field.lo.double() - 0.5, field.hi.double())
    mapper.carry_over(field)
    new = mapper.optimizer_for(field)
    assert new is not opt and [k[1] for k in mapper.optimizers if k[0] == id(field)] == [id(field.features)]
    got = new.state[field.features]
    torch.testing.assert_close(got["exp_avg"], field.regrid(st["features"]["exp_avg"], old_cells), rtol=0, atol=0)
    torch.testing.assert_close(got["exp_avg_sq"], field.regrid(st["features"]["exp_avg_sq"], old_cells), rtol=0, atol=0)
    assert float(got["step"]) == float(st["features"]["step"]) == 3
    dec = new.state[next(field.geo_decoder.parameters())]
    torch.testing.assert_close(dec["exp_avg"], st["decoder"]["exp_avg"], rtol=0, atol=0)
    mapper.run(field, rgb, depth, kfs.poses[1].clone(), 2, [0], max_depth)        # and it steps on
    assert float(new.state[field.features]["step"]) == 5
    assert all(torch.isfinite(p).all() for p in field.parameters())


def test_global_keyframes_touch_at_most_max_submaps():
    cfg = load_config(None, CFG + ["global_ba.keyframes=6"])
    K = torch.tensor([[20.0, 0, 16], [0, 20, 12], [0, 0, 1]])
    kfs = KeyframeDatabase(K, H, W, "cpu")
    for i in range(16):                                               # 4 submaps x 4 keyframes
        kfs.add(i, torch.zeros(H, W, 3, dtype=torch.uint8), torch.ones(H, W), torch.eye(4), submap=i // 4)
    mapper = Mapper(cfg.mapping, cfg.loss, cfg.render, cfg.field.truncation, kfs, cfg.global_ba)
    for limit, want in ((1, 4), (2, 6), (None, 6)):                   # one submap has only 4 keyframes
        for _ in range(5):
            ids = mapper.global_keyframes(limit)
            subs = {kfs.frames[i].submap for i in ids}
            assert len(ids) == want and len(set(ids)) == want
            assert limit is None or len(subs) <= limit
    assert len({kfs.frames[i].submap for _ in range(10) for i in mapper.global_keyframes(None)}) == 4

