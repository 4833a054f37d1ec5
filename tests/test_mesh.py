"""Mesh extraction: the masked lattice evaluates the SDF only where marching cubes reads it."""
import numpy as np
import torch

from plgslam.mesh import extract_mesh, query_grid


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
