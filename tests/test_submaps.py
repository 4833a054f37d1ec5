"""Progressive submaps: allocation, the switching rule with hysteresis, freezing, spilling, and IDW fusion."""
import gc
import pathlib
import subprocess
import sys

import pytest
import torch

from plgslam.config import FieldConfig, SubmapConfig
from plgslam.field import TriplaneField
from plgslam.submaps import FusedField, StreamedBlend, SubmapManager

from _common import DEVICES, seeded

FCFG = FieldConfig(geo_voxels=(0.5, 0.25), app_voxels=(0.5, 0.25), channels=4, hidden=16, oneblob_bins=4)
SCFG = SubmapConfig(size=2.0, margin=0.5, hysteresis=0.3, spill=False)   # spill: its own tests below


def _manager(**kw):
    cfg = SubmapConfig(**{**SCFG.__dict__, **kw})
    return SubmapManager(cfg, FCFG, "torch", "cpu", generator=seeded(0))


def _record_moves(manager, log):
    """Wrap every submap field's .to so the device it is sent to is recorded in ``log``."""
    for i, s in enumerate(manager.submaps):
        if getattr(s.field, "_wrapped", False):
            continue
        orig = s.field.to

        def to(*args, _i=i, _orig=orig, **kw):
            log.append((_i, str(args[0]) if args else str(kw.get("device"))))
            return _orig(*args, **kw)
        s.field.to = to
        s.field._wrapped = True
    return log


def test_allocate_box_and_active():
    m = _manager()
    assert len(m) == 0
    c = torch.tensor([0.3, -0.2, 1.1])
    assert m.allocate(c) == 0 and m.active == 0 and len(m) == 1
    s = m.submaps[0]
    assert s.half == pytest.approx(1.0)
    assert s.centre.dtype == torch.float64 and torch.allclose(s.centre, c.double())
    ext = s.half + SCFG.margin
    assert (m.field.lo <= c - ext + 1e-6).all() and (m.field.hi >= c + ext - 1e-6).all()
    assert m.field is s.field


def test_stays_inside_core_plus_hysteresis():
    m = _manager()
    m.allocate(torch.zeros(3))
    for p in ([0.5, 0.0, 0.0], [1.0, -1.0, 0.9], [1.29, 1.29, -1.29], [-1.25, 0.0, 0.0], [0.0, 0.0, 0.0]):
        assert m.update(torch.tensor(p)) is None, p
    assert len(m) == 1 and m.active == 0


def test_switches_when_leaving_and_reactivates_old_submap_on_return():
    m = _manager()
    m.allocate(torch.zeros(3))
    assert m.update(torch.tensor([1.35, 0.0, 0.0])) == "allocated"       # beyond 1.0 + 0.3
    assert len(m) == 2 and m.active == 1
    assert torch.allclose(m.submaps[1].centre, torch.tensor([1.35, 0.0, 0.0], dtype=torch.float64))
    # back towards the first one, but still inside the new core + hysteresis: no change
    assert m.update(torch.tensor([0.2, 0.0, 0.0])) is None and m.active == 1
    # further back: the first submap's core holds the camera -> re-activated, nothing new
    assert m.update(torch.tensor([-0.5, 0.0, 0.0])) == "reactivated"
    assert m.active == 0 and len(m) == 2
    # somewhere new in y: a third submap
    assert m.update(torch.tensor([-0.5, 2.0, 0.0])) == "allocated" and m.active == 2 and len(m) == 3


def _trained_like(field, gen):
    """Give ``field`` random non-initial features, decoders and sharpness (as if trained)."""
    with torch.no_grad():
        for q in field.parameters():
            q.copy_(torch.randn(q.shape, generator=gen, dtype=q.dtype))


@pytest.mark.parametrize("grown", [False, True])
def test_an_inheriting_field_reproduces_its_parent_where_the_boxes_overlap(grown):
    """Tri-planes only (the one-blob box differs between fields): inside both boxes the child's
    SDF and colour equal the parent's; its decoders are copies, its seen grids empty."""
    cfg = FieldConfig(**{**FCFG.__dict__, "joint_encoding": False})
    gen = seeded(3)
    parent = TriplaneField(torch.tensor([-1.0, -1.0, -0.5]), torch.tensor([1.0, 1.5, 0.5]), cfg, "torch", generator=gen)
    if grown:                                    # a parent grown beyond its creation box: shifted lattice
        parent.grow(torch.tensor([-2.0, -1.0, -0.5]), torch.tensor([1.0, 1.5, 1.0]))
    _trained_like(parent, gen)
    parent.mark_seen(torch.zeros(1, 3))
    child = TriplaneField(torch.tensor([0.0, 0.5, -1.0]), torch.tensor([2.5, 2.5, 1.0]), cfg, "torch", generator=gen)
    fresh = child.features.detach().clone()
    child.inherit(parent)
    lo, hi = torch.maximum(parent.lo, child.lo), torch.minimum(parent.hi, child.hi)
    x = lo + (hi - lo) * torch.rand(500, 3, generator=gen)
    x = x.double()                               # in fp64 the two boxes' normalisations round alike
    for got, want in zip(child.double()(x), parent.double()(x)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert torch.equal(child.log_beta, parent.log_beta)
    assert not child.seen.any() and not child.observed.any()
    beyond = torch.tensor([[2.3, 2.3, 0.0]])                   # in the child's box only: not all texels copied
    assert not torch.equal(child.features.detach(), fresh)
    assert not torch.allclose(child.sdf(beyond.double()), parent.sdf(beyond.double()))


def test_a_new_submap_inherits_from_the_active_one_only_when_asked():
    for inherit in (False, True):
        m = _manager(inherit=inherit)
        m.allocate(torch.zeros(3))
        _trained_like(m.field, seeded(5))
        old = m.field
        m.allocate(torch.tensor([1.5, 0.0, 0.0]))
        same = [torch.equal(a, b) for a, b in zip(m.field.geo_decoder.parameters(), old.geo_decoder.parameters())]
        assert all(same) if inherit else not any(same), inherit


def test_frozen_submap_moves_to_host_and_active_to_device():
    m = _manager()
    m.allocate(torch.zeros(3))
    log = []
    _record_moves(m, log)
    m.update(torch.tensor([2.0, 0.0, 0.0]))                  # allocates submap 1
    assert (0, "cpu") in log
    _record_moves(m, log)
    log.clear()
    m.update(torch.tensor([0.0, 0.0, 0.0]))                  # re-activates submap 0
    assert (1, "cpu") in log and (0, "cpu") in log           # 1 frozen to host, 0 to m.device (= cpu)
    assert log.index((1, "cpu")) < log.index((0, "cpu"))
    log.clear()
    m.release(keep=[])
    assert log == [(1, "cpu")]                               # only non-active submaps are released


def test_a_frozen_submap_keeps_no_gradients():
    m = _manager()
    m.allocate(torch.zeros(3))
    x = torch.rand(64, 3) - 0.5
    m.field.sdf(x).square().sum().backward()
    assert any(p.grad is not None for p in m.field.parameters())
    m.update(torch.tensor([2.0, 0.0, 0.0]))                  # submap 0 frozen
    assert all(p.grad is None for p in m.submaps[0].field.parameters())


def test_covering():
    m = _manager()
    m.allocate(torch.zeros(3))
    m.update(torch.tensor([2.5, 0.0, 0.0]))
    assert m.covering(torch.tensor([[0.0, 0.0, 0.0]])) == [0]
    assert m.covering(torch.tensor([[2.5, 0.0, 0.0]])) == [1]
    assert m.covering(torch.tensor([[1.25, 0.0, 0.0]])) == [0, 1]             # overlap
    assert m.covering(torch.tensor([[9.0, 9.0, 9.0]])) == []
    assert m.covering(torch.tensor([[9.0, 9.0, 9.0], [0.0, 0.0, 0.0]])) == [0]


# ---- FusedField ----------------------------------------------------------------------------------

def _two_fields():
    torch.manual_seed(0)
    a = TriplaneField(torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]), FCFG, "torch",
                      generator=seeded(1))
    torch.manual_seed(1)
    b = TriplaneField(torch.tensor([0.5, -1.0, -1.0]), torch.tensor([2.5, 1.0, 1.0]), FCFG, "torch",
                      generator=seeded(2))
    with torch.no_grad():
        a.features.normal_(0, 0.3, generator=seeded(3))
        b.features.normal_(0, 0.3, generator=seeded(4))
    ca, cb = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([1.5, 0.0, 0.0])
    return a, b, FusedField([a, b], [ca, cb], power=2.0)


def _line(x0, x1, n):
    x = torch.linspace(x0, x1, n)
    return torch.stack([x, torch.full_like(x, 0.1), torch.full_like(x, -0.2)], -1)


def test_fused_equals_the_only_submap_that_contains_the_point():
    a, b, f = _two_fields()
    only_a = _line(-0.9, 0.4, 30)
    only_b = _line(1.1, 2.4, 30)
    assert a.contains(only_a).all() and not b.contains(only_a).any()
    assert b.contains(only_b).all() and not a.contains(only_b).any()
    with torch.no_grad():
        for x, g in ((only_a, a), (only_b, b)):
            s, c = f(x)
            s_ref, c_ref = g(x)
            torch.testing.assert_close(s, s_ref, atol=1e-6, rtol=0)
            torch.testing.assert_close(c, c_ref, atol=1e-6, rtol=0)
            torch.testing.assert_close(f.sdf(x), s_ref, atol=1e-6, rtol=0)
        out = torch.tensor([[5.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])
        assert torch.equal(f(out)[0], torch.ones(2)) and not f.contains(out).any()


def test_idw_weights_normalised():
    a, b, f = _two_fields()
    x = torch.cat([_line(-0.9, 2.4, 200), torch.tensor([[5.0, 0.0, 0.0]])])
    w, any_in = f.weights(x)
    assert w.shape == (201, 2)
    torch.testing.assert_close(w[:-1].sum(-1), torch.ones(200))
    assert any_in[:-1].all() and not any_in[-1] and torch.equal(w[-1], torch.zeros(2))
    assert (w >= 0).all()
    # inside the overlap: weights are 1/d^2, tapered to 0 over the last f.taper metres of each box
    ov = _line(0.55, 0.95, 9)
    wo, _ = f.weights(ov)
    da, db = ov.norm(dim=-1), (ov - torch.tensor([1.5, 0.0, 0.0])).norm(dim=-1)
    ta = (torch.minimum(ov - a.lo, a.hi - ov).min(-1).values / f.taper).clamp(0, 1)
    tb = (torch.minimum(ov - b.lo, b.hi - ov).min(-1).values / f.taper).clamp(0, 1)
    ua, ub = ta / da ** 2, tb / db ** 2
    torch.testing.assert_close(wo[:, 0], ua / (ua + ub))
    # the fused value is the convex combination of the two submaps
    with torch.no_grad():
        s = f.sdf(ov)
        sa, sb = a.sdf(ov), b.sdf(ov)
    torch.testing.assert_close(s, wo[:, 0] * sa + wo[:, 1] * sb)


def test_fusion_follows_the_submap_that_saw_the_point():
    a, b, f = _two_fields()
    ov = _line(0.65, 0.85, 5)                                 # inside both boxes, half a seen cell from the faces
    da, db = ov.norm(dim=-1), (ov - torch.tensor([1.5, 0.0, 0.0])).norm(dim=-1)
    ta = (torch.minimum(ov - a.lo, a.hi - ov).min(-1).values / f.taper).clamp(0, 1)
    tb = (torch.minimum(ov - b.lo, b.hi - ov).min(-1).values / f.taper).clamp(0, 1)
    ua, ub = ta / da ** 2, tb / db ** 2                       # the plain IDW weights
    a.mark_seen(ov)                                           # only a observed this surface
    w, _ = f.weights(ov)
    torch.testing.assert_close(w.sum(-1), torch.ones(5))
    u = f.unseen
    torch.testing.assert_close(w[:, 1], u * u * ub / (ua + u * u * ub))   # b never observed it: 1e-6 of its weight
    b.mark_seen(_line(0.3, 0.3, 1).expand(50, 3), origin=torch.tensor([2.3, 0.1, -0.2]))  # b's rays crossed it
    assert b.is_observed(ov).all() and not b.is_seen(ov).any()
    w, _ = f.weights(ov)
    torch.testing.assert_close(w[:, 1], u * ub / (ua + u * ub))           # free space: 1e-3 of its weight
    assert (w[:, 1] < 1e-2).all()
    with torch.no_grad():
        s, sa, sb = f.sdf(ov), a.sdf(ov), b.sdf(ov)
    assert ((s - sa).abs() <= 1e-2 * (sb - sa).abs() + 1e-7).all()
    plain = FusedField(f.fields, list(f.centres), power=2.0, unseen=1.0)
    torch.testing.assert_close(plain.weights(ov)[0][:, 0], ua / (ua + ub))   # unseen=1: plain IDW
    b.mark_seen(ov)                                           # both saw it: plain IDW again
    wo, _ = f.weights(ov)
    torch.testing.assert_close(wo[:, 0], ua / (ua + ub))


def test_fusion_prefers_the_submap_whose_rays_crossed_the_point_over_an_untrained_one():
    a, b, f = _two_fields()
    ov = _line(0.65, 0.85, 5)
    b.mark_seen(_line(2.4, 2.4, 1), origin=torch.tensor([0.6, 0.1, -0.2]))  # b saw free space up to x = 2.4
    assert b.is_observed(ov).all() and not a.is_observed(ov).any()
    w, _ = f.weights(ov)
    assert (w[:, 1] > 0.99).all()                             # a's untrained features barely count
    fa = FusedField([a], [f.centres[0]])
    assert not f.is_observed(_line(-0.9, 0.3, 10)).any() and f.is_observed(ov).all()
    assert not fa.is_observed(ov).any()


def test_surface_share_is_the_blend_carried_by_submaps_that_saw_a_surface():
    a, b, f = _two_fields()
    ov = _line(0.65, 0.85, 5)                                 # inside both boxes
    out = torch.tensor([[5.0, 0.0, 0.0]])
    assert torch.equal(f.surface_share(ov), torch.zeros(5)) and float(f.surface_share(out)) == 0.0
    b.mark_seen(_line(2.4, 2.4, 1), origin=torch.tensor([0.6, 0.1, -0.2]))   # b's rays crossed ov, no surface
    assert b.is_observed(ov).all() and not f.is_seen(ov).any()
    assert (f.surface_share(ov) == 0).all()                   # b carries the blend, but saw only free space
    a.mark_seen(ov)                                           # a saw a surface at ov
    w, _ = f.weights(ov)
    torch.testing.assert_close(f.surface_share(ov), w[:, 0])  # a's weight, b's is 1e-3 of its IDW weight
    assert (f.surface_share(ov) > 0.99).all()
    b.mark_seen(ov)                                           # both saw it
    torch.testing.assert_close(f.surface_share(ov), torch.ones(5))
    assert float(f.surface_share(out)) == 0.0


def test_seen_weight_is_one_near_seen_surface_zero_far_and_continuous():
    a, _, _ = _two_fields()
    p = torch.tensor([[0.05, 0.05, 0.05]])
    a.mark_seen(p)
    cell = a.seen_cell
    centre = a.lo + (torch.floor((p - a.lo) / cell) + 0.5) * cell
    assert float(a.seen_weight(centre)) == pytest.approx(1.0)
    assert float(a.seen_weight(centre + torch.tensor([3 * cell, 0, 0]))) == 0.0
    assert float(a.seen_weight(torch.tensor([[5.0, 0.0, 0.0]]))) == 0.0      # outside the box
    x = centre + torch.linspace(0, 3 * cell, 301)[:, None] * torch.tensor([1.0, 0, 0])
    sw = a.seen_weight(x)
    assert (sw[1:] - sw[:-1]).abs().max() < 0.02 and bool((sw[1:] <= sw[:-1] + 1e-6).all())
    assert torch.equal(a.is_seen(centre + torch.tensor([[cell, 0, 0]])), torch.tensor([True]))


def test_fused_is_continuous_inside_the_overlap():
    _, _, f = _two_fields()
    x = _line(0.55, 0.95, 401)                                # strictly inside both boxes
    with torch.no_grad():
        s, c = f(x)
    assert (s[1:] - s[:-1]).abs().max() < 0.05
    assert (c[1:] - c[:-1]).abs().max() < 0.05
    # over 2e-4 m inside the overlap the SDF changes by far less than the 1e-2 allowed at the faces below
    y = torch.stack([_line(0.75 - 1e-4, 0.75 - 1e-4, 1)[0], _line(0.75 + 1e-4, 0.75 + 1e-4, 1)[0]])
    with torch.no_grad():
        sy = f.sdf(y)
    assert abs(float(sy[1] - sy[0])) < 1e-3


def test_fused_is_continuous_across_the_box_faces():
    _, _, f = _two_fields()
    eps = 1e-4
    x = torch.stack([_line(0.5 - eps, 0.5 - eps, 1)[0], _line(0.5 + eps, 0.5 + eps, 1)[0],
                     _line(1.0 - eps, 1.0 - eps, 1)[0], _line(1.0 + eps, 1.0 + eps, 1)[0]])
    with torch.no_grad():
        s = f.sdf(x)
    assert abs(float(s[1] - s[0])) < 1e-2 and abs(float(s[3] - s[2])) < 1e-2


def test_single_field_fusion_is_the_field():
    a, _, _ = _two_fields()
    f = FusedField([a], [torch.zeros(3)])
    x = _line(-0.9, 0.9, 20)
    with torch.no_grad():
        torch.testing.assert_close(f(x)[0], a(x)[0])
    assert torch.equal(f.beta, a.beta) and f.features is a.features and f.backend == "torch"


def test_manager_fused_covers_all_submaps():
    m = _manager()
    m.allocate(torch.zeros(3))
    m.update(torch.tensor([2.0, 0.0, 0.0]))
    f = m.fused()
    assert len(f.fields) == 2 and f.fields[0] is m.submaps[0].field
    torch.testing.assert_close(f.centres, torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    assert len(m.fused([1]).fields) == 1


def _state(field):
    return {k: v.detach().cpu().clone() for k, v in field.state_dict().items()}


def _same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("device", DEVICES)
def test_a_spilled_submap_leaves_memory_and_comes_back_exactly(tmp_path, device):
    m = SubmapManager(SubmapConfig(**{**SCFG.__dict__, "spill": True, "spill_dir": str(tmp_path)}),
                      FCFG, "torch", device, generator=seeded(0))
    m.allocate(torch.zeros(3))
    with torch.no_grad():
        m.field.features.add_(torch.randn(m.field.features.shape, generator=seeded(1)).to(device))
        m.field.seen[:2] = True
    before, box = _state(m.field), (m.field.lo.cpu(), m.field.hi.cpu())
    assert m.update(torch.tensor([2.0, 0.0, 0.0])) == "allocated"
    rng = torch.get_rng_state()
    s0 = m.submaps[0]
    assert not s0.in_memory and s0.path.is_file() and s0.path.parent.parent == tmp_path
    assert torch.equal(s0.lo, box[0]) and torch.equal(s0.hi, box[1])     # its box is known without reading it
    assert m.covering(torch.tensor([[1.0, 0.0, 0.0]])) == [0, 1]
    assert m.update(torch.tensor([0.0, 0.0, 0.0])) == "reactivated"
    assert s0.in_memory and m.field.features.device.type == device and not m.submaps[1].in_memory
    assert _same_state(_state(m.field), before)
    assert torch.equal(torch.get_rng_state(), rng)          # reading a field back draws nothing from the run's RNG


def test_a_spilled_submap_keeps_what_changed_while_it_was_read_back(tmp_path):
    m = _manager(spill=True, spill_dir=str(tmp_path))
    m.allocate(torch.zeros(3))
    m.allocate(torch.tensor([2.0, 0.0, 0.0]))
    fields = {0: m.submaps[0].field}                         # e.g. global BA trains a frozen submap
    with torch.no_grad():
        fields[0].features.mul_(2.0).add_(0.5)
        fields[0].shift(torch.tensor([0.1, 0.0, 0.0]))
    changed = _state(fields[0])
    m.release()
    assert not m.submaps[0].in_memory and m.spilled == 2
    assert torch.allclose(m.submaps[0].lo, changed["lo"])
    assert _same_state(_state(m.submaps[0].field), changed)
    assert _same_state(m.submaps[0].saved_state()["state"], changed)


def test_without_spill_frozen_submaps_stay_in_memory():
    m = _manager(spill=False)
    m.allocate(torch.zeros(3))
    m.allocate(torch.tensor([2.0, 0.0, 0.0]))
    m.release()
    assert m.submaps[0].in_memory and m.submaps[0].path is None and m.spill_dir is None


def test_the_spill_folder_goes_with_the_manager(tmp_path):
    m = _manager(spill=True, spill_dir=str(tmp_path))
    m.allocate(torch.zeros(3))
    m.allocate(torch.tensor([2.0, 0.0, 0.0]))
    folder = m.spill_dir
    assert folder.is_dir() and len(list(folder.glob("*.pt"))) == 1
    del m
    gc.collect()
    assert not folder.exists() and tmp_path.is_dir()        # the run's folder only, not the one it was given


def test_the_spill_folder_of_a_killed_run_goes_at_the_next_spill(tmp_path):
    """kill -9 runs no clean-up; the next manager spilling into the same place removes what it
    left, and not the folder of a live one."""
    spill = ("import sys, time, torch\nfrom plgslam.config import FieldConfig, SubmapConfig\n"
             "from plgslam.submaps import SubmapManager\n"
             "m = SubmapManager(SubmapConfig(size=2.0, margin=0.5, spill=True, spill_dir=sys.argv[1]),\n"
             "                  FieldConfig(channels=4, geo_voxels=(0.5,), app_voxels=(0.5,)), 'torch', 'cpu')\n"
             "m.allocate(torch.zeros(3)); m.allocate(torch.tensor([2.0, 0.0, 0.0]))\n"
             "print(m.spill_dir, flush=True); time.sleep(60)\n")
    killed = subprocess.Popen([sys.executable, "-c", spill, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        left = pathlib.Path(killed.stdout.readline().strip())
    finally:
        killed.kill()
        killed.wait()
    assert left.parent == tmp_path and list(left.glob("*.pt"))
    live = _manager(spill=True, spill_dir=str(tmp_path))
    live.allocate(torch.zeros(3))
    live.allocate(torch.tensor([2.0, 0.0, 0.0]))
    assert not left.exists() and live.spill_dir.is_dir()
    later = _manager(spill=True, spill_dir=str(tmp_path))
    later.allocate(torch.zeros(3))
    later.allocate(torch.tensor([2.0, 0.0, 0.0]))
    assert live.spill_dir.is_dir() and later.spill_dir.is_dir()      # a live run's folder stays


def test_an_unwritable_spill_dir_is_named_in_the_error(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    m = _manager(spill=True, spill_dir=str(blocker / "spill"))
    m.allocate(torch.zeros(3))
    with pytest.raises(OSError, match="submaps.spill_dir"):
        m.allocate(torch.tensor([2.0, 0.0, 0.0]))
    assert len(m) == 1 and m.active == 0 and m.submaps[0].in_memory   # nothing lost, nothing half-made


def _three_trained_submaps(**kw):
    """A manager with three overlapping submaps of random (trained-like) fields, each of which saw
    a surface on part of its box; the third is active."""
    m = _manager(**kw)
    gen = seeded(3)
    for c in ([0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 1.5, 0.0]):
        m.allocate(torch.tensor(c))
        _trained_like(m.field, gen)
        m.field.mark_seen(torch.tensor(c) + 0.8 * torch.rand(200, 3, generator=gen) - 0.4)
    m.field.log_beta.data.fill_(0.0)
    return m


def test_the_blend_one_submap_at_a_time_equals_the_fused_field(tmp_path):
    m = _three_trained_submaps(spill=True, spill_dir=str(tmp_path))
    x = torch.rand(3000, 3, generator=seeded(4)) * torch.tensor([5.0, 4.5, 3.0]) - torch.tensor([1.5, 1.5, 1.5])
    with torch.no_grad():
        fused = m.fused()
        sdf, rgb = fused(x)
        share, observed = fused.surface_share(x), fused.is_observed(x)
    m.release()
    blend = StreamedBlend(m, [0, 1, 2], chunk=700)
    inside = fused.weights(x)[1]
    assert 0 < int(inside.sum()) < len(x)                    # points in one, in several and in no box
    # the weights are normalised after the sum, not before: the same up to rounding (measured worst:
    # 1.5e-5 on |sdf| up to 209, i.e. 7e-8 relative; 1.2e-7 on colour; 0 on the share)
    torch.testing.assert_close(blend.sdf(x), sdf, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(blend.rgb(x), rgb, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(blend.surface_share(x), share, rtol=1e-5, atol=1e-6)
    assert torch.equal(blend.is_observed(x), observed)
    assert torch.equal(blend.sdf(x)[~inside], torch.ones(int((~inside).sum())))


def test_the_blend_holds_one_frozen_submap_at_a_time(tmp_path):
    m = _three_trained_submaps(spill=True, spill_dir=str(tmp_path))
    held = []
    for _ in StreamedBlend(m, [0, 1, 2]).each_submap():
        held.append([i for i, s in enumerate(m.submaps) if s.in_memory and i != m.active])
    assert held == [[0], [1], []]                           # the active one (2) stays; each frozen one goes back
    assert not m.submaps[0].in_memory and not m.submaps[1].in_memory and m.submaps[2].in_memory
