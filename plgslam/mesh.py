"""Mesh extraction: marching cubes (scikit-image) of the SDF, vertex colours from the colour decoder."""
from __future__ import annotations

import numpy as np
import torch
import trimesh
from skimage import measure

from .geometry import invert, transform
from .submaps import StreamedBlend


def lattice(lo: torch.Tensor, hi: torch.Tensor, voxel: float, within=None):
    """The points (M, 3) of the lattice of spacing ``voxel`` over [lo, hi] (on ``lo``'s device),
    and its axes (list of 1-D np arrays). ``within`` ((3,), (3,)): only its points in that box,
    which are the same points as without it."""
    axes = [torch.arange(float(a), float(b) + 1e-6, voxel) for a, b in zip(lo.tolist(), hi.tolist())]
    if within is not None:
        axes = [a[(a >= float(w0)) & (a <= float(w1))] for a, w0, w1 in zip(axes, *(w.tolist() for w in within))]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).to(lo.device)
    return grid, [a.numpy() for a in axes]


@torch.no_grad()
def evaluate(fn, points: torch.Tensor, chunk: int | None = 65536) -> torch.Tensor:
    """``fn`` (M, 3) -> (M, ...) over ``points`` (M >= 1) in chunks (None: all at once), on the CPU."""
    if chunk is None:
        return fn(points).cpu()
    return torch.cat([fn(points[i:i + chunk]).cpu() for i in range(0, points.shape[0], chunk)])


@torch.no_grad()
def query_grid(fn, lo: torch.Tensor, hi: torch.Tensor, voxel: float, chunk: int = 65536):
    """Evaluate ``fn`` (M, 3) -> (M, ...) on the lattice of spacing ``voxel`` over [lo, hi].
    Returns (values (nx, ny, nz, ...), axes list of 1-D np arrays)."""
    grid, axes = lattice(lo, hi, voxel)
    vals = evaluate(fn, grid, chunk)
    return vals.reshape(*[len(a) for a in axes], *vals.shape[1:]), axes


@torch.no_grad()
def seen_mask(points: torch.Tensor, keyframes, truncation: float, stride: int = 1) -> torch.Tensor:
    """(M,) bool: points inside the frustum of some keyframe and no deeper than its observed
    surface + truncation (space the camera saw)."""
    seen = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    K = keyframes.K
    for i in range(0, len(keyframes), stride):
        _, depth = keyframes.image(i)
        pc = transform(invert(keyframes.poses[i]), points)
        z = pc[:, 2]
        u = torch.round(K[0, 0] * pc[:, 0] / z.clamp_min(1e-6) + K[0, 2]).long()
        v = torch.round(K[1, 1] * pc[:, 1] / z.clamp_min(1e-6) + K[1, 2]).long()
        ok = (z > 0.05) & (u >= 0) & (u < keyframes.width) & (v >= 0) & (v < keyframes.height)
        d = torch.zeros_like(z)
        d[ok] = depth[v[ok], u[ok]]
        seen |= ok & (d > 0) & (z <= d + truncation)
    return seen


@torch.no_grad()
def seen_bounds(keyframes, truncation: float, margin: float):
    """((3,), (3,)) CPU box holding every point :func:`seen_mask` can pass: the keyframes' camera
    centres and their pixels' rays out to the observed depth + ``truncation``, widened by a pixel's
    footprint at the farthest such depth and by ``margin``; None without keyframes or valid depth."""
    lo = hi = None
    K, far = keyframes.K, 0.0
    for i in range(len(keyframes)):
        _, depth = keyframes.image(i)
        v, u = torch.nonzero(depth > 0, as_tuple=True)
        if not len(u):
            continue
        z = depth[v, u] + truncation
        pc = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        T = keyframes.poses[i]
        pts = torch.cat([transform(T, pc), T[:3, 3][None]])
        lo = pts.min(0).values if lo is None else torch.minimum(lo, pts.min(0).values)
        hi = pts.max(0).values if hi is None else torch.maximum(hi, pts.max(0).values)
        far = max(far, float(z.max()))
    if lo is None:
        return None
    pad = far / float(min(K[0, 0], K[1, 1])) + margin        # a pixel's width at the farthest depth
    return (lo.cpu() - pad, hi.cpu() + pad)


@torch.no_grad()
def extract_mesh(sdf_fn, color_fn, lo: torch.Tensor, hi: torch.Tensor, voxel: float,
                 mask_fn=None, chunk: int | None = 65536, within=None) -> trimesh.Trimesh:
    """Zero level set of ``sdf_fn`` over [lo, hi]; ``mask_fn`` (M, 3) -> bool limits it to
    observed space. Vertex colours (uint8) come from ``color_fn`` (M, 3) -> (M, 3) in [0, 1].
    With a mask, ``sdf_fn`` is evaluated only at the corners of the cubes marching cubes visits
    (the mask dilated by one voxel); the mesh is the same as with it evaluated everywhere.
    The functions see ``chunk`` points at a time (None: all of them in one call). ``within``: a box
    outside which the mask holds nowhere (e.g. :func:`seen_bounds`); only the lattice inside it is made."""
    grid, axes = lattice(lo, hi, voxel, within)
    if not grid.shape[0]:
        return trimesh.Trimesh()
    shape = [len(a) for a in axes]
    if mask_fn is None:
        sdf, mask = evaluate(sdf_fn, grid, chunk).reshape(shape), None
    else:
        mask = evaluate(mask_fn, grid, chunk).reshape(shape).bool()
        if not mask.any():
            return trimesh.Trimesh()
        corners = torch.nn.functional.max_pool3d(mask[None, None].float(), 3, 1, 1)[0, 0] > 0
        sdf = torch.ones(shape)                        # outside: no cube visited reads it
        sdf[corners] = evaluate(sdf_fn, grid[corners.reshape(-1).to(grid.device)], chunk).float()
        mask = mask.numpy()
    vol = sdf.numpy().astype(np.float32)
    if not (vol.min() < 0 < vol.max()):
        return trimesh.Trimesh()
    try:
        verts, faces, _, _ = measure.marching_cubes(vol, level=0.0, spacing=(voxel,) * 3, mask=mask)
    except (ValueError, RuntimeError):
        return trimesh.Trimesh()
    verts = verts + np.array([a[0] for a in axes])
    v = torch.from_numpy(verts).float().to(lo.device)
    colors = evaluate(color_fn, v, chunk) if len(v) else v
    rgba = np.concatenate([(colors.clamp(0, 1).cpu().numpy() * 255).astype(np.uint8),
                           np.full((len(verts), 1), 255, np.uint8)], 1)
    return trimesh.Trimesh(verts, faces, vertex_colors=rgba, process=False)


_SEEN_CHUNK = 1 << 18                 #: points per keyframe-visibility test


def visible(fused, p: torch.Tensor, keyframes, truncation: float, surface_share: float, device) -> torch.Tensor:
    """(M,) bool: points ``p`` (M, 3) where the fusion is carried by submaps that saw a surface
    (share >= ``surface_share``; with 0, points some submap observed) and that some keyframe saw
    (the keyframe test, the costly one, only where the first holds). A zero crossing in space that
    was only crossed by rays, or at the edge of what a submap saw, is no observed surface."""
    ok = fused.surface_share(p) >= surface_share if surface_share > 0 else fused.is_observed(p)
    ok = ok.to(p.device)
    if bool(ok.any()):
        ok[ok.clone()] = evaluate(lambda q: seen_mask(q.to(device), keyframes, truncation), p[ok],
                                  _SEEN_CHUNK).to(p.device)
    return ok


def mesh_submaps(submaps, keyframes, cfg, ids: list[int], voxel: float, progress=None) -> trimesh.Trimesh:
    """Mesh of submaps ``ids`` of the manager ``submaps`` fused by IDW, limited (with
    ``cfg.mesh.visibility``) to space seen by a keyframe and observed by a submap. One submap is
    meshed on the device in chunks; several are blended on the CPU one at a time
    (:class:`~plgslam.submaps.StreamedBlend`), so meshing holds one of them in memory, not all.
    ``progress(done, total)``: at the start, after each submap of each pass over them, at the end."""
    device = submaps.device
    total = 1 if len(ids) == 1 else (3 if cfg.mesh.visibility else 2) * len(ids)
    done = [0]

    def step(n: int = 1):
        done[0] = min(done[0] + n, total)
        if progress is not None:
            progress(done[0], total)
    step(0)
    lo = torch.stack([submaps.submaps[i].lo for i in ids]).min(0).values
    hi = torch.stack([submaps.submaps[i].hi for i in ids]).max(0).values
    with torch.no_grad():
        if len(ids) == 1:
            f, chunk, lo, hi = submaps.fused(ids), 65536, lo.to(device), hi.to(device)
            rgb = lambda p: f(p)[1]        # noqa: E731
        else:
            f, chunk = StreamedBlend(submaps, ids, on_submap=step), None
            rgb = f.rgb
        tr, mask_fn, within = cfg.field.truncation, None, None
        if cfg.mesh.visibility:           # the lattice only where a keyframe saw
            mask_fn = lambda p: visible(f, p, keyframes, tr, cfg.mesh.surface_share, device)   # noqa: E731
            within = seen_bounds(keyframes, tr, 2 * voxel)
        mesh = extract_mesh(f.sdf, rgb, lo, hi, voxel, mask_fn, chunk, within)
    submaps.release()
    step(total)                           # also where a pass was not needed
    return mesh
