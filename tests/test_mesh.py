"""Mesh extraction: the masked lattice evaluates the SDF only where marching cubes reads it."""
import numpy as np
import torch

from plgslam.datasets import SyntheticScene
from plgslam.keyframes import KeyframeDatabase
from plgslam.mesh import extract_mesh, lattice, query_grid, seen_bounds, seen_mask


def _bumpy_sphere(x):
    """SDF-like field with a wavy zero level set around the origin, radius about 0.6."""
    r = x.norm(dim=-1)
    return r - 0.6 - 0.08 * torch.sin(7 * x[:, 0]) * torch.cos(5 * x[:, 1])


def _grey(x):
    return torch.full_like(x, 0.5)


def _mask_everywhere_evaluated(sdf_fn, mask_fn, lo, hi, voxel):
    """The reference: SDF and mask on the whole lattice, then scikit-image's masked marching cubes."""
    from skimage import measure
    sdf, _ = query_grid(sdf_fn, lo, hi, voxel)
    mask, _ = query_grid(mask_fn, lo, hi, voxel)
    return measure.marching_cubes(sdf.numpy().astype(np.float32), 0.0, spacing=(voxel,) * 3,
                                  mask=mask.numpy().astype(bool))[:2]


def test_masked_mesh_is_the_mesh_of_the_sdf_evaluated_everywhere():
    g = torch.Generator().manual_seed(int(torch.randint(0, 2**31, ()).item()))
    centres = torch.rand(6, 3, generator=g) * 1.6 - 0.8
    mask_fn = lambda x: (torch.cdist(x, centres) < 0.45).any(-1)          # noqa: E731  blobs of kept space
    lo, hi, voxel = torch.full((3,), -1.0), torch.full((3,), 1.0), 0.05
    calls = []
    sdf_fn = lambda x: (calls.append(x.shape[0]), _bumpy_sphere(x))[1]     # noqa: E731
    mesh = extract_mesh(sdf_fn, _grey, lo, hi, voxel, mask_fn)
    verts, faces = _mask_everywhere_evaluated(_bumpy_sphere, mask_fn, lo, hi, voxel)
    assert len(faces) > 0
    np.testing.assert_allclose(np.asarray(mesh.vertices), verts + lo.numpy(), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(mesh.faces), faces)
    lattice_points = 41 ** 3
    assert 0 < sum(calls) < lattice_points        # only near the kept space


def test_unmasked_mesh_lies_on_the_zero_level_set():
    lo, hi, voxel = torch.full((3,), -1.0), torch.full((3,), 1.0), 0.04
    mesh = extract_mesh(_bumpy_sphere, _grey, lo, hi, voxel)
    v = torch.as_tensor(np.asarray(mesh.vertices), dtype=torch.float32)
    assert len(v) > 1000
    assert _bumpy_sphere(v).abs().max() < 0.02     # linear interpolation on a 4 cm lattice
    assert (np.asarray(mesh.visual.vertex_colors)[:, :3] == 127).all()


def test_empty_mask_or_no_crossing_gives_an_empty_mesh():
    lo, hi = torch.full((3,), -1.0), torch.full((3,), 1.0)
    assert len(extract_mesh(_bumpy_sphere, _grey, lo, hi, 0.1, lambda x: torch.zeros(len(x), dtype=torch.bool)).faces) == 0
    assert len(extract_mesh(lambda x: x.norm(dim=-1) + 1, _grey, lo, hi, 0.1).faces) == 0


def test_seen_bounds_hold_every_point_a_keyframe_saw():
    scene = SyntheticScene(width=32, height=24, n_frames=6)
    K = torch.tensor(scene.intrinsics.K, dtype=torch.float32)
    db = KeyframeDatabase(K, 24, 32, "cpu")
    for i in (0, 5):
        f = scene[i]
        db.add(i, torch.from_numpy(f.rgb), torch.from_numpy(f.depth), torch.from_numpy(f.pose))
    lo, hi = seen_bounds(db, 0.1, 0.0)
    x = torch.rand(400000, 3, generator=torch.Generator().manual_seed(0)) * 16 - 8     # a 16 m cube
    seen = seen_mask(x, db, 0.1)
    inside = ((x >= lo) & (x <= hi)).all(-1)
    assert seen.sum() > 1000 and not (seen & ~inside).any()    # all seen points inside the bounds
    assert inside.float().mean() < 0.5                          # which are much smaller than the cube
    lo2, hi2 = seen_bounds(db, 0.1, 0.3)
    torch.testing.assert_close((lo - lo2, hi2 - hi), (torch.full((3,), 0.3), torch.full((3,), 0.3)))
    assert seen_bounds(KeyframeDatabase(K, 24, 32, "cpu"), 0.1, 0.0) is None


def test_a_lattice_within_a_box_is_the_same_points():
    lo, hi = torch.tensor([-1.0, -0.5, 0.0]), torch.tensor([1.0, 0.5, 0.7])
    full, _ = lattice(lo, hi, 0.1)
    part, axes = lattice(lo, hi, 0.1, within=(torch.tensor([-0.33, -2.0, 0.2]), torch.tensor([0.41, 0.2, 0.5])))
    keep = ((full >= torch.tensor([-0.33, -2.0, 0.2])) & (full <= torch.tensor([0.41, 0.2, 0.5]))).all(-1)
    assert torch.equal(part, full[keep]) and [len(a) for a in axes] == [8, 8, 4]
