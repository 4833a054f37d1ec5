"""TriplaneField: shapes, box handling, grow() keeping the map, the seen grid, one-blob encoding."""
import pytest
import torch

from plgslam.config import FieldConfig
from plgslam.field import TriplaneField, decode, mlp, one_blob, snap_box

from _common import seeded

CFG = FieldConfig(geo_voxels=(0.4, 0.2), app_voxels=(0.4, 0.1), channels=4, hidden=16, oneblob_bins=8)


def _field(lo=(-0.5, -0.3, 0.1), hi=(0.7, 0.5, 1.3), cfg=CFG, seed=0):
    torch.manual_seed(seed)                               # decoder init
    return TriplaneField(torch.tensor(lo), torch.tensor(hi), cfg, backend="torch", generator=seeded(seed))


def _inside(f, n, gen, lo=None, hi=None):
    lo = f.lo if lo is None else torch.as_tensor(lo, dtype=torch.float32)
    hi = f.hi if hi is None else torch.as_tensor(hi, dtype=torch.float32)
    return lo + (hi - lo) * torch.rand(n, 3, generator=gen)


def test_snap_box_outwards_to_step():
    lo, hi = snap_box([-0.5, -0.3, 0.1], [0.7, 0.5, 1.3], 0.4)
    assert lo == [-2, -1, 0] and hi == [2, 2, 4]
    lo, hi = snap_box([0.8, 0.0, 0.0], [0.8, 0.0, 0.4], 0.4)     # degenerate extent still >= 1 cell
    assert hi[0] - lo[0] >= 1 and hi[1] - lo[1] >= 1 and (lo[2], hi[2]) == (0, 1)


def test_box_contains_requested_and_is_aligned():
    f = _field()
    assert (f.lo <= torch.tensor([-0.5, -0.3, 0.1])).all() and (f.hi >= torch.tensor([0.7, 0.5, 1.3])).all()
    torch.testing.assert_close(f.lo / f.step, torch.round(f.lo / f.step))
    torch.testing.assert_close(f.hi / f.step, torch.round(f.hi / f.step))
    assert f.features.shape == (f.layout.num_texels, CFG.channels)
    assert f.layout.num_levels == 4


def test_output_shapes_and_ranges():
    f = _field()
    x = _inside(f, 257, seeded(1))
    sdf, rgb = f(x)
    assert sdf.shape == (257,) and rgb.shape == (257, 3)
    assert ((rgb >= 0) & (rgb <= 1)).all() and torch.isfinite(sdf).all()
    torch.testing.assert_close(f.sdf(x), sdf)
    assert f.beta.item() == pytest.approx(CFG.beta_init)
    # differentiable w.r.t. the features and both decoders
    (sdf.sum() + rgb.sum()).backward()
    assert f.features.grad is not None and f.features.grad.abs().sum() > 0
    assert all(p.grad is not None for p in f.geo_decoder.parameters())
    assert all(p.grad is not None for p in f.color_decoder.parameters())


def test_sdf_is_one_outside_the_box():
    f = _field()
    g = seeded(2)
    x = _inside(f, 200, g)
    axis = torch.randint(0, 3, (200,), generator=g)
    side = torch.rand(200, generator=g) < 0.5
    span = (f.hi - f.lo)[axis]
    off = 0.01 + torch.rand(200, generator=g)
    x[torch.arange(200), axis] = torch.where(side, f.hi[axis] + off, f.lo[axis] - off)
    assert not f.contains(x).any()
    sdf, rgb = f(x)
    assert torch.equal(sdf, torch.ones(200)) and torch.equal(f.sdf(x), torch.ones(200))
    assert rgb.shape == (200, 3) and span.min() > 0
    # inside, the decoder output is used (not the constant)
    assert not torch.equal(f.sdf(_inside(f, 50, g)), torch.ones(50))


@pytest.mark.parametrize("joint", [True, False])
def test_grow_keeps_the_map_at_the_same_world_points(joint):
    cfg = FieldConfig(**{**CFG.__dict__, "joint_encoding": joint})
    f = _field(cfg=cfg)
    with torch.no_grad():                                  # a non-trivial map
        f.features.normal_(0, 0.5, generator=seeded(3))
    g = seeded(4)
    x = _inside(f, 500, g)
    before_sdf, before_rgb = (t.detach().clone() for t in f(x))
    old_lo, old_hi, old_n = f.lo.clone(), f.hi.clone(), f.features.shape[0]
    assert f.grow(torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1])) is True
    assert (f.lo <= old_lo).all() and (f.hi >= old_hi).all() and (f.lo < old_lo).any()
    assert f.features.shape[0] > old_n and isinstance(f.features, torch.nn.Parameter)
    after_sdf, after_rgb = f(x)
    torch.testing.assert_close(after_sdf, before_sdf, atol=1e-6, rtol=0)
    torch.testing.assert_close(after_rgb, before_rgb, atol=1e-6, rtol=0)
    # grown space is covered and evaluates to decoder output, not the "outside" constant
    y = torch.tensor([[-1.2, 1.3, 2.0]])
    assert f.contains(y).all() and f.sdf(y).item() != 1.0


def test_grow_leaves_the_default_generator_alone_and_is_reproducible():
    # A CUDA-graph capture in the tracking thread owns the default CUDA generator; a draw from
    # it in the mapping thread's grow() failed the run ("Offset increment outside graph capture").
    lo, hi = torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1])
    a, b = _field(), _field()
    b.features.data.copy_(a.features.data)
    state = torch.get_rng_state()
    assert a.grow(lo, hi) is True
    assert torch.equal(torch.get_rng_state(), state)
    torch.rand(7)                                          # the default generator moves on; grow does not follow
    assert b.grow(lo, hi) is True and torch.equal(a.features, b.features)


def test_regrid_moves_per_texel_state_with_the_growth():
    f = _field()
    with torch.no_grad():
        f.features.normal_(0, 0.5, generator=seeded(5))
    old, old_cells = f.features.detach().clone(), f.cells
    assert f.grow(torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1])) is True
    moved = f.regrid(old, old_cells)
    assert moved.shape == f.features.shape
    kept = moved.abs().sum(-1) > 0                          # the rows that came from the old box
    assert int(kept.sum()) == int((old.abs().sum(-1) > 0).sum()) and not kept.all()
    torch.testing.assert_close(moved[kept], f.features.detach()[kept], rtol=0, atol=0)   # where grow put them
    assert moved[~kept].abs().max() == 0                    # new texels start with zero state


def test_grow_inside_the_box_is_a_no_op():
    f = _field()
    feats = f.features
    assert f.grow(f.lo + 0.1, f.hi - 0.1) is False
    assert f.features is feats


def test_grow_with_non_dividing_voxels_is_refused_or_exact():
    cfg = FieldConfig(**{**CFG.__dict__, "geo_voxels": (0.4, 0.15), "app_voxels": (0.4, 0.15)})
    try:
        f = _field(cfg=cfg)
    except ValueError:
        return                                              # refusing the config is a fine fix
    with torch.no_grad():
        f.features.normal_(0, 0.5, generator=seeded(3))
    x = _inside(f, 300, seeded(5))
    before = f.sdf(x).detach().clone()
    f.grow(torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1]))
    torch.testing.assert_close(f.sdf(x), before, atol=1e-6, rtol=0)


def test_shift_moves_the_field_rigidly_and_growth_and_a_reload_keep_the_shift():
    f = _field()
    with torch.no_grad():
        f.features.normal_(0, 0.5, generator=seeded(3))
    x = _inside(f, 400, seeded(4))
    p = torch.tensor([[0.1, 0.1, 0.5]])
    f.mark_seen(p)
    sdf, rgb = (t.detach().clone() for t in f(x))
    d = torch.tensor([0.037, -0.121, 0.05], dtype=torch.float64)        # not a multiple of any voxel
    f.shift(d)
    xs = x + d.float()
    for got, want in zip(f(xs), (sdf, rgb)):
        torch.testing.assert_close(got, want, atol=2e-5, rtol=0)       # float32 round-off of x + d: 5e-6 measured
    assert f.is_seen(p + d.float()).all() and f.contains(xs).all()
    lo, hi = f.box
    torch.testing.assert_close(lo, torch.tensor(f.cells[0], dtype=torch.float64) * f.step + d)
    assert f.grow(lo - 1.0, hi) is True                                 # grows on the shifted lattice
    for got, want in zip(f(xs), (sdf, rgb)):
        torch.testing.assert_close(got, want, atol=2e-5, rtol=0)
    g = TriplaneField.from_state(f.cells, f.state_dict(), CFG, backend="torch")
    torch.testing.assert_close(g(xs)[0], f(xs)[0], atol=0, rtol=0)
    old = {k: v for k, v in f.state_dict().items() if k != "offset"}   # a checkpoint from before shifts
    h = TriplaneField.from_state(f.cells, old, CFG, backend="torch")
    assert h.offset.abs().sum() == 0


def test_mark_seen_is_seen_and_grow_keeps_it():
    f = _field()
    p = torch.tensor([[0.1, 0.1, 0.5]])
    assert not f.is_seen(p).any()
    f.mark_seen(p)
    assert f.seen.sum() == 1
    c = f.seen_cell
    near = p + torch.tensor([[c * 0.9, 0.0, 0.0], [0.0, -c * 0.9, 0.0], [0.0, 0.0, c * 0.9]])
    far = p + torch.tensor([[3 * c, 0.0, 0.0], [0.0, 0.0, -3 * c]])
    outside = torch.tensor([[5.0, 5.0, 5.0], [-5.0, 0.0, 0.5]])
    assert f.is_seen(p).all() and f.is_seen(near).all()
    assert not f.is_seen(far).any() and not f.is_seen(outside).any()
    f.mark_seen(outside)                                   # ignored, no error
    assert f.seen.sum() == 1
    f.grow(torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1]))
    assert f.seen.sum() == 1
    assert f.is_seen(p).all() and not f.is_seen(far).any()


def test_the_dilated_grid_is_kept_until_the_grid_changes_or_the_field_moves():
    f = _field()
    first = f._dilated("seen")
    assert f._dilated("seen") is first and float(first.sum()) == 0.0         # kept between calls
    f.mark_seen(torch.tensor([[0.1, 0.1, 0.5]]))                              # written in place
    marked = f._dilated("seen")
    assert marked is not first and float(marked.sum()) == 27.0                # the cell and its 26 neighbours
    f.grow(torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1]))   # replaced
    assert f._dilated("seen").shape == f.seen.shape != marked.shape
    f.to(torch.float32)                                                       # moving drops the copy
    assert "_dilation" not in f.__dict__ and float(f._dilated("seen").sum()) == 27.0


def test_mark_seen_with_an_origin_marks_the_free_space_on_each_ray_and_grow_keeps_it():
    f = _field()
    o = torch.tensor([0.1, 0.1, 0.1])
    ends = torch.tensor([[0.1, 0.1, 0.9], [0.7, 0.1, 0.1]])
    f.mark_seen(ends, origin=o)
    c = f.seen_cell
    on_rays = torch.cat([o + t * (ends - o) for t in torch.linspace(0, 1, 7)])
    off = torch.tensor([[0.7, 0.1, 0.9], [0.1, 0.7, 0.1]])    # 0.6 m from both rays, many cells
    assert f.is_observed(on_rays).all() and not f.is_observed(off).any()
    assert f.is_seen(ends).all() and not f.is_seen(on_rays[:4]).any()     # surfaces only at the ends
    assert f.seen.sum() == 2 and f.observed.sum() >= 2 * round(0.8 / c) - 1
    assert f.observed_weight(on_rays).min() > 0.99 and float(f.observed_weight(off).max()) == 0.0
    n = int(f.observed.sum())
    f.grow(torch.tensor([-1.3, -0.3, 0.1]), torch.tensor([0.7, 1.4, 2.1]))
    assert int(f.observed.sum()) == n and f.is_observed(on_rays).all() and not f.is_observed(off).any()


def test_one_blob_shape_and_range():
    u = torch.rand(100, 3, generator=seeded(6))
    b = one_blob(u, 16)
    assert b.shape == (100, 48)
    assert (b >= 0).all() and (b <= 1).all()
    # every coordinate has one blob of height >= exp(-1/8) (its nearest bin is <= half a bin away)
    assert (b.view(100, 3, 16).max(-1).values >= torch.exp(torch.tensor(-0.125)) - 1e-6).all()
    # the peak of every coordinate's blob sits in the bin that holds it
    peak = b.view(100, 3, 16).argmax(-1)
    torch.testing.assert_close(peak, torch.clamp((u * 16).long(), max=15))
    # exactly 1 at a bin centre; clamped outside [0, 1]
    centre = torch.tensor([[0.5 / 16, 8.5 / 16, 15.5 / 16]])
    assert torch.allclose(one_blob(centre, 16).view(3, 16).max(-1).values, torch.ones(3))
    torch.testing.assert_close(one_blob(torch.tensor([[-3.0, 2.0, 0.5]]), 16),
                               one_blob(torch.tensor([[0.0, 1.0, 0.5]]), 16))


def test_joint_encoding_false_path():
    cfg = FieldConfig(**{**CFG.__dict__, "joint_encoding": False})
    f = _field(cfg=cfg)
    c = cfg.channels
    assert f.geo_decoder[0].in_features == len(cfg.geo_voxels) * c
    assert f.color_decoder[0].in_features == cfg.latent + len(cfg.app_voxels) * c
    fj = _field()
    assert fj.geo_decoder[0].in_features == len(CFG.geo_voxels) * c + 3 * CFG.oneblob_bins
    x = _inside(f, 64, seeded(7))
    sdf, rgb = f(x)
    assert sdf.shape == (64,) and rgb.shape == (64, 3) and torch.isfinite(sdf).all()
    # with zero features and no one-blob input, the output does not depend on the position
    with torch.no_grad():
        f.features.zero_()
    s = f.sdf(x)
    assert torch.allclose(s, s[:1].expand_as(s))
    with torch.no_grad():
        fj.features.zero_()
    assert not torch.allclose(fj.sdf(x), fj.sdf(x)[:1].expand(64))   # the joint path still varies


def test_normalise_maps_box_to_unit_cube():
    f = _field()
    torch.testing.assert_close(f.normalise(torch.stack([f.lo, f.hi])), torch.tensor([[0.0] * 3, [1.0] * 3]))


def test_decode_equals_the_decoder_on_the_concatenated_parts():
    """field.decode applies the first layer part by part: the values and the gradients of the
    decoder on the concatenation, in fp64 to rounding."""
    g = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    net = mlp(112, 32, 2, 32).double()
    parts = [torch.randn(300, d, generator=g, dtype=torch.float64, requires_grad=True) for d in (64, 16, 32)]
    got = decode(net, parts)
    want = net(torch.cat(parts, -1))
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    w = torch.randn(got.shape, generator=g, dtype=torch.float64)
    g_got = torch.autograd.grad(got, parts + list(net.parameters()), w)
    g_want = torch.autograd.grad(want, parts + list(net.parameters()), w)
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
