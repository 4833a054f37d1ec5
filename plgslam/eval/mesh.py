"""Mesh accuracy / completion / completion ratio (NICE-SLAM, ESLAM style) with frustum culling,
and optionally with the ground truth also culled to the surface the camera observed."""
from __future__ import annotations

import numpy as np

__all__ = ["mesh_metrics", "mesh_metrics_both", "point_metrics", "sample_points", "frustum_mask", "observed_mask",
           "nearest_distances"]


def sample_points(mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points sampled uniformly by area on a trimesh.Trimesh."""
    import trimesh
    if len(mesh.faces) == 0:
        raise ValueError("mesh has no faces")
    pts, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(pts, dtype=np.float64)


def frustum_mask(points, poses, intrinsics, depth_range=(0.0, 10.0)) -> np.ndarray:
    """(M,) bool: which points (M, 3) project inside the image of at least one T_wc (N, 4, 4)
    with camera-space z in ``depth_range`` (no occlusion test)."""
    return _seen(points, poses, intrinsics, depth_range)


def observed_mask(points, poses, intrinsics, depths, tolerance=0.05, depth_range=(0.0, 10.0)) -> np.ndarray:
    """(M,) bool: points (M, 3) that some camera T_wc (N, 4, 4) observed: inside its image, z in
    ``depth_range`` and no deeper than its depth map (N of (H, W), metres, 0 = invalid) at the
    nearest pixel + ``tolerance`` m. ``depths`` may be any iterable aligned with ``poses``
    (e.g. a generator over a dataset's frames). Occluded surface and surface behind holes of
    the depth map are left out."""
    return _seen(points, poses, intrinsics, depth_range, depths, tolerance)


def _frustum_planes(K, depth_range) -> tuple[np.ndarray, np.ndarray]:
    """(normals (3, 6), offsets (6,)) in camera space: a point p is in the view where
    ``p @ normals + offsets`` is >= 0 in its first four entries (image edges) and > 0 in the
    last two (near, far)."""
    N = np.array([[K.fx, 0, K.cx + 0.5], [-K.fx, 0, K.width - 0.5 - K.cx], [0, K.fy, K.cy + 0.5],
                  [0, -K.fy, K.height - 0.5 - K.cy], [0, 0, 1.0], [0, 0, -1.0]]).T
    return N, np.array([0, 0, 0, 0, -depth_range[0], depth_range[1]], dtype=np.float64)


def _seen(points, poses, intrinsics, depth_range, depths=None, tolerance=0.0) -> np.ndarray:
    K = intrinsics
    pts = np.asarray(points, dtype=np.float64)
    seen = np.zeros(len(pts), bool)
    depths = iter(depths) if depths is not None else None
    N, off = _frustum_planes(K, depth_range)
    for T in np.asarray(poses, dtype=np.float64):
        depth = None if depths is None else np.asarray(next(depths), dtype=np.float64)
        if depth is not None and depth.shape != (K.height, K.width):
            raise ValueError(f"depth map of shape {depth.shape}, expected {(K.height, K.width)} (the intrinsics' size)")
        todo = np.flatnonzero(~seen)
        if todo.size == 0:
            break
        if not np.isfinite(T).all():
            continue
        R, t = T[:3, :3], T[:3, 3]
        A = R @ N                                  # the planes in world space: (R^T (p - t)) . n = p . (R n) - t . (R n)
        vals = pts[todo] @ A + (off - t @ A)
        ok = (vals[:, :4] >= 0).all(1) & (vals[:, 4] > 0) & (vals[:, 5] > 0)
        if depth is not None:
            i = np.flatnonzero(ok)
            pc = (pts[todo[i]] - t) @ R            # world -> camera: R^T (p - t)
            z = pc[:, 2]
            u, v = K.fx * pc[:, 0] / z + K.cx, K.fy * pc[:, 1] / z + K.cy
            d = depth[np.clip(np.rint(v), 0, K.height - 1).astype(int), np.clip(np.rint(u), 0, K.width - 1).astype(int)]
            ok[i] = (d > 0) & (z <= d + tolerance)
        seen[todo[ok]] = True
    return seen


def mesh_metrics(est_mesh, gt_mesh, poses=None, intrinsics=None, n_points=200000, threshold=0.05,
                 seed=0, cull=True, depth_range=(0.0, 10.0), gt_depths=None, occlusion_tolerance=0.05) -> dict:
    """Accuracy, completion (mean nearest-neighbour distances, cm) and completion ratio (% of GT
    points within ``threshold`` m of the estimate) between two trimesh meshes.

    ``n_points`` are sampled on each mesh (seeds ``seed`` for the estimate, ``seed + 1`` for GT).
    With ``cull`` and both ``poses`` (N, 4, 4) T_wc and ``intrinsics`` given, only points seen
    by at least one camera (inside the image, depth within ``depth_range``) are kept on both.
    With ``gt_depths`` (the cameras' depth maps, see :func:`observed_mask`) the GT points are
    further culled to the surface the cameras observed for completion (occluded GT surface, which
    no method can reconstruct, is not counted missing); accuracy stays measured against the
    frustum-culled GT, so it is unchanged, and the estimate keeps the frustum culling alone.
    Note: even identical meshes score about ``0.5 / sqrt(n_points / area)`` (2D Poisson
    nearest-neighbour distance; ~1.6 cm for 200 m^2 at 200k points), as in the published protocol.
    """
    culled = cull and poses is not None and intrinsics is not None
    depths = gt_depths if culled else None
    frustum, observed = _metrics(est_mesh, gt_mesh, poses if culled else None, intrinsics, n_points, threshold, seed,
                                 depth_range, depths, occlusion_tolerance, depths is None)
    return frustum if depths is None else observed


def mesh_metrics_both(est_mesh, gt_mesh, poses, intrinsics, gt_depths, n_points=200000, threshold=0.05, seed=0,
                      depth_range=(0.0, 10.0), occlusion_tolerance=0.05) -> tuple[dict, dict]:
    """(:func:`mesh_metrics` without ``gt_depths``, the same with them), from one sampling."""
    return _metrics(est_mesh, gt_mesh, poses, intrinsics, n_points, threshold, seed, depth_range, gt_depths,
                    occlusion_tolerance, True)


def _metrics(est_mesh, gt_mesh, poses, intrinsics, n_points, threshold, seed, depth_range, gt_depths, tolerance,
             frustum: bool) -> tuple[dict | None, dict | None]:
    """(frustum-culled metrics if ``frustum`` else None, observed-GT metrics if ``gt_depths`` else None);
    no culling at all without ``poses``."""
    p_est, p_gt = sample_points(est_mesh, n_points, seed), sample_points(gt_mesh, n_points, seed + 1)
    if poses is not None:
        p_est = p_est[frustum_mask(p_est, poses, intrinsics, depth_range)]
        p_gt = p_gt[frustum_mask(p_gt, poses, intrinsics, depth_range)]
    gt_sets = [p_gt] if frustum else []
    if gt_depths is not None:     # observed points lie in the frustum: test only those
        gt_sets.append(p_gt[observed_mask(p_gt, poses, intrinsics, gt_depths, tolerance, depth_range)])
    out = _scores(p_est, p_gt, gt_sets, threshold)
    return (out[0] if frustum else None), (out[-1] if gt_depths is not None else None)


def point_metrics(p_est, p_gt, threshold=0.05, p_gt_completion=None) -> dict:
    """:func:`mesh_metrics` of point sets: estimated (M, 3) and ground-truth (G, 3) points;
    completion is measured on ``p_gt_completion`` (C, 3) instead where given."""
    return _scores(p_est, p_gt, [p_gt if p_gt_completion is None else p_gt_completion], threshold)[0]


#: (distance bound m, voxel m) per tier of :func:`nearest_distances`: distances up to 10 cm are exact;
#: those up to 50 cm are measured to one point per 1 cm cube of the other set (at most 1.7 cm over),
#: those beyond to one per 5 cm cube (at most 8.7 cm over, on distances over 50 cm). A k-d tree query
#: visits every point within the distance it finds: exact far distances at 1M points took minutes
#: where most of the GT was not reconstructed.
TIERS = ((0.10, 0.0), (0.50, 0.01), (np.inf, 0.05))


def _one_per_voxel(points, voxel: float) -> np.ndarray:
    """Indices of one of ``points`` (P, 3) in each occupied cube of edge ``voxel``."""
    c = np.floor(points / voxel).astype(np.int64)
    c -= c.min(0)
    span = c.max(0) + 1
    return np.unique((c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2], return_index=True)[1]


def nearest_distances(points, queries) -> np.ndarray:
    """(Q,) distance from each of ``queries`` (Q, 3) to the nearest of ``points`` (P, 3): exact up to
    10 cm, beyond it slightly over (see :data:`TIERS`)."""
    from scipy.spatial import cKDTree
    d = np.full(len(queries), np.inf)
    todo = np.arange(len(queries))
    for bound, voxel in TIERS:
        sub = points if voxel == 0 else points[_one_per_voxel(points, voxel)]
        d[todo] = cKDTree(sub).query(queries[todo], distance_upper_bound=bound, workers=-1)[0]
        todo = todo[~np.isfinite(d[todo])]
        if not len(todo):
            break
    return d


def _scores(p_est, p_gt, gt_sets, threshold) -> list[dict]:
    """Accuracy of ``p_est`` against ``p_gt`` (once), completion on each of ``gt_sets``."""
    if len(p_est) == 0 or len(p_gt) == 0 or any(len(g) == 0 for g in gt_sets):
        raise ValueError("no mesh point left after culling")
    acc = float(nearest_distances(p_gt, p_est).mean() * 100)
    out = []
    for g in gt_sets:
        d_comp = nearest_distances(p_est, g)
        out.append(dict(accuracy_cm=acc, completion_cm=float(d_comp.mean() * 100),
                        completion_ratio_pct=float((d_comp < threshold).mean() * 100),
                        n_est_points=len(p_est), n_gt_points=len(g)))
    return out
