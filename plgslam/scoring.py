"""Scores of a run: ATE, RPE, mesh accuracy/completion against a GT mesh, depth L1 on keyframes.

Used at the end of ``plgslam run`` and by ``plgslam eval RUN``, which recomputes them from a
run folder (trajectory.txt, mesh.ply, run.json, checkpoint.pt) with GT found automatically:
Replica in the NICE-SLAM layout keeps the scene's mesh beside its folder (``Replica/room0_mesh.ply``),
ScanNet inside it (``scene0000_00/scene0000_00_vh_clean_2.ply``).
"""
from __future__ import annotations

import json
import pathlib

import numpy as np

from . import eval as ev

#: sample points per mesh: at 200k the metric's own floor (identical meshes) is about 1.1 cm on a room
MESH_POINTS = 1_000_000
#: keyframes rendered for depth L1 (evenly spread over the database)
DEPTH_KEYFRAMES = 50
MESH_KEYS = ("accuracy_cm", "completion_cm", "completion_ratio_pct")


def find_gt_mesh(data) -> pathlib.Path | None:
    """The GT mesh of dataset folder ``data``: Replica's ``../<scene>_mesh.ply`` or ScanNet's
    ``*_vh_clean_2.ply``; None if there is none (or ``data`` is no folder)."""
    root = pathlib.Path(str(data or ""))
    if not data or not root.is_dir():
        return None
    found = [root.parent / f"{root.name}_mesh.ply"] + sorted(root.glob("*_vh_clean_2.ply"))
    return next((p for p in found if p.is_file()), None)


def load_mesh(path):
    """A trimesh.Trimesh from a mesh file (PLY, OBJ, ...); one clear error if it holds no faces."""
    import trimesh
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {path} does not exist")
    mesh = trimesh.load(str(path), force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh file {path} holds no triangles")
    return mesh


def gt_mesh_of(dataset):
    """The GT mesh of an opened dataset: its own (the synthetic scene's) or :func:`find_gt_mesh`
    of its folder; None if it has none."""
    from .datasets import SyntheticScene
    if isinstance(dataset, SyntheticScene):
        return dataset.gt_mesh()
    path = find_gt_mesh(getattr(dataset, "root", ""))
    return load_mesh(path) if path is not None else None


class Steps:
    """A count of evaluation steps for a progress callback ``fn(done, total)`` (or None)."""

    def __init__(self, fn, total: int):
        self.fn, self.total, self.done = fn, total, 0

    def __call__(self, n: int = 1) -> None:
        self.done += n
        if self.fn is not None:
            self.fn(min(self.done, self.total), self.total)


def pose_alignment(poses, gt_poses, axis: float = 1.0) -> np.ndarray:
    """(4, 4) rigid est -> GT transform fitting the camera positions and the tips of their axes
    (``axis`` m along x, y, z) of T_wc (N, 4, 4): well posed even for a short straight path, where
    positions alone (the ATE's alignment) leave the rotation about the path free."""
    P, G = np.asarray(poses, np.float64), np.asarray(gt_poses, np.float64)
    ok = np.isfinite(P).all((1, 2)) & np.isfinite(G).all((1, 2))
    pts = lambda T: np.concatenate([T[:, :3, 3]] + [T[:, :3, 3] + axis * T[:, :3, k] for k in range(3)])  # noqa: E731
    return ev.umeyama(pts(P[ok]), pts(G[ok]))[0]


def trajectory_scores(poses, gt_poses) -> tuple[dict, dict] | None:
    """(metrics {'ate', 'rpe'}, the ATE dict with its alignment) of T_wc (N, 4, 4) against GT;
    None without usable GT (fewer than two frames with finite GT)."""
    if gt_poses is None or len(poses) < 2:
        return None
    gt = np.asarray(gt_poses, dtype=np.float64)
    if np.isfinite(gt).all((1, 2)).sum() < 2:
        return None
    a = ev.ate(poses, gt)
    out = {"ate": {k: a[k] for k in ("rmse_cm", "mean_cm", "median_cm", "max_cm")}}
    try:
        out["rpe"] = ev.rpe(poses, gt, 1)
    except ValueError:
        pass
    return out, a


def mesh_scores(mesh, gt_mesh, gt_poses, intrinsics, depths, n_points: int = MESH_POINTS) -> dict:
    """{'mesh', 'mesh_observed'}: ``mesh`` (already in the GT frame) against ``gt_mesh``, both culled
    to the cameras' frusta (the published protocol); 'mesh_observed' culls the GT further to the
    surface the ``depths`` (an iterable of (H, W) maps aligned with ``gt_poses``) observed. Without
    poses or intrinsics: uncropped, 'mesh' only."""
    if gt_poses is None or intrinsics is None:
        m = ev.mesh_metrics(mesh, gt_mesh, n_points=n_points, cull=False)
        return {"mesh": {k: m[k] for k in MESH_KEYS}, "mesh_points": n_points}
    ok = np.isfinite(np.asarray(gt_poses)).all((1, 2))
    frustum, observed = ev.mesh_metrics_both(mesh, gt_mesh, np.asarray(gt_poses)[ok], intrinsics,
                                             (d for d, good in zip(depths, ok) if good), n_points=n_points)
    return {"mesh": {k: frustum[k] for k in MESH_KEYS}, "mesh_observed": {k: observed[k] for k in MESH_KEYS},
            "mesh_points": n_points}


def keyframe_ids(n: int, most: int = DEPTH_KEYFRAMES) -> list[int]:
    """Up to ``most`` of ``n`` keyframe ids, evenly spread, first and last included."""
    if n <= most:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, most)})


def keyframe_depth_l1(slam, ids: list[int], step=None, stride: int = 2) -> dict:
    """Depth L1 (cm) between the depth rendered from each keyframe's own submap at its (refined)
    pose and the keyframe's observed depth, over valid pixels of every ``stride``-th row and column;
    mean over keyframes ``ids``. Rays sample around the observed depth, as in NICE-SLAM's protocol.
    ``step()`` after each keyframe."""
    import torch

    from .render import render_image
    kf, values = slam.keyframes, []
    K = slam.K.clone()
    K[:2] /= stride                    # pixel (u, v) of this camera is pixel (stride u, stride v) of the keyframe's
    with torch.no_grad():
        for k in ids:
            field = slam.submaps.submaps[kf.frames[k].submap].field.to(slam.device)
            depth = kf.image(k)[1][::stride, ::stride].contiguous()
            rendered, _ = render_image(field, kf.poses[k], K, depth.shape[0], depth.shape[1],
                                       slam.cfg.render, depth=depth, max_depth=slam.max_depth)
            values.append(ev.depth_l1_cm(rendered, depth))
            if step is not None:
                step()
    slam.submaps.release()
    v = np.asarray(values, dtype=np.float64)
    return {"mean_cm": float(np.nanmean(v)) if np.isfinite(v).any() else None,
            "median_cm": float(np.nanmedian(v)) if np.isfinite(v).any() else None, "keyframes": len(ids),
            "pixel_stride": stride}


def score(poses, gt_poses, mesh, gt_mesh=None, intrinsics=None, depths=None, slam=None,
          n_points: int = MESH_POINTS, progress=None, traj=None) -> tuple[dict, np.ndarray | None]:
    """(metrics, the 4x4 est -> GT alignment (:func:`pose_alignment`) or None) of a run's T_wc ``poses`` (N, 4, 4) and
    ``mesh`` against whatever GT is given; ``depths()`` gives the frames' depth maps (for the
    observed-surface culling), ``slam`` its state (for depth L1). ``traj``: trajectory_scores of
    the run when already computed (False: none). ``progress(done, total)`` after each step."""
    ids = keyframe_ids(len(slam.keyframes)) if slam is not None and slam.keyframes is not None else []
    steps = Steps(progress, 2 + len(ids))
    metrics, align = {}, None
    t = trajectory_scores(poses, gt_poses) if traj is None else (traj or None)
    if t is not None:
        metrics.update(t[0])
        align = pose_alignment(poses, gt_poses)
    steps()
    if gt_mesh is not None and mesh is not None and len(mesh.faces):
        m = mesh.copy()
        if align is not None:
            m.apply_transform(align)                     # compare in the GT frame
        frames = depths() if depths is not None and gt_poses is not None else None
        cull = frames is not None and align is not None
        metrics.update(mesh_scores(m, gt_mesh, gt_poses if cull else None, intrinsics if cull else None,
                                   frames, n_points))
        metrics["mesh_frame"] = "aligned by the trajectory" if align is not None else "as estimated (no GT poses)"
    steps()
    if ids:
        metrics["depth_l1"] = keyframe_depth_l1(slam, ids, steps)
    return metrics, align


def associate(timestamps, gt_timestamps, gt_poses, max_gap: float = 0.02) -> np.ndarray:
    """GT T_wc (N, 4, 4) at each of ``timestamps`` (N,): the nearest GT stamp within ``max_gap``
    seconds, NaN where none is."""
    ts, gts = np.asarray(timestamps, np.float64), np.asarray(gt_timestamps, np.float64)
    order = np.argsort(gts)
    gts, gp = gts[order], np.asarray(gt_poses, np.float64)[order]
    j = np.clip(np.searchsorted(gts, ts), 1, len(gts) - 1) if len(gts) > 1 else np.zeros(len(ts), int)
    j = np.where(np.abs(gts[j - 1] - ts) < np.abs(gts[j] - ts), j - 1, j) if len(gts) > 1 else j
    out = gp[j].copy()
    out[np.abs(gts[j] - ts) > max_gap] = np.nan
    return out


def evaluate_folder(run, gt_mesh=None, gt_traj=None, n_points: int = MESH_POINTS, progress=None,
                    log=print) -> dict:
    """Recompute the scores of run folder ``run`` and write metrics.json (updated),
    alignment.txt (est -> GT, 4x4) and mesh_gt_frame.ply (the mesh in the GT frame).

    GT poses: ``gt_traj`` (TUM file, matched by timestamp), else the dataset's (run.json). GT mesh:
    ``gt_mesh``, else the dataset's (Replica, ScanNet: :func:`find_gt_mesh`; the synthetic scene's).
    Depth L1 needs the run's checkpoint.pt."""
    from .datasets import open_dataset
    if int(n_points) < 1000:
        raise ValueError(f"--points must be at least 1000 (sample points per mesh), got {n_points}")
    if gt_traj is not None and not pathlib.Path(gt_traj).is_file():
        raise FileNotFoundError(f"GT trajectory {gt_traj} does not exist (expected a TUM-format file)")
    run = pathlib.Path(run)
    traj = run / "trajectory.txt"
    if not traj.is_file():
        raise FileNotFoundError(f"{traj} not found (is {run} a finished run folder?)")
    ts, poses = ev.load_trajectory_tum(traj)
    meta = json.loads((run / "run.json").read_text()) if (run / "run.json").is_file() else {}
    dataset = None
    if meta.get("data") is not None and (meta["data"] == "demo" or pathlib.Path(meta["data"]).is_dir()):
        dataset = open_dataset(meta["data"], **meta.get("dataset_options", {}))
    elif meta.get("data") is not None:
        log(f"dataset {meta['data']} (from run.json) not found: no frustum culling, no dataset GT")
    n = len(poses)
    if gt_traj is not None:
        gts, gtp = ev.load_trajectory_tum(gt_traj)
        gt_poses = associate(ts, gts, gtp)
    elif dataset is not None and dataset.has_gt:
        gt_poses = np.asarray(dataset.gt_poses(), np.float64)[:n]
    else:
        gt_poses = None
    if gt_poses is not None and len(gt_poses) != n:
        raise ValueError(f"{len(gt_poses)} GT poses for the {n} poses of {traj}")
    gt_path = gt_mesh or find_gt_mesh(meta.get("data"))
    gt = load_mesh(gt_path) if gt_path is not None else (gt_mesh_of(dataset) if dataset is not None else None)
    mesh = load_mesh(run / "mesh.ply") if (run / "mesh.ply").is_file() else None
    slam = None
    if (run / "checkpoint.pt").is_file():
        from .slam import SLAM
        slam = SLAM.load(run / "checkpoint.pt")
    depths = None
    if dataset is not None and gt_traj is None:
        depths = lambda: (dataset[i].depth for i in range(n))       # noqa: E731
    intr = dataset.intrinsics if dataset is not None else None
    metrics, align = score(poses, gt_poses, mesh, gt, intr, depths, slam, n_points, progress)
    if gt_path is not None:
        metrics["gt_mesh"] = str(gt_path)
    old = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").is_file() else {}
    for k in ("ate", "rpe", "mesh", "mesh_observed", "depth_l1", "mesh_frame", "mesh_points", "gt_mesh"):
        old.pop(k, None)
    old.update(metrics)
    write_alignment(run, align, mesh)
    ev.save_metrics_json(run / "metrics.json", old)
    return old


def write_alignment(run: pathlib.Path, align, mesh) -> None:
    """alignment.txt (the 4x4 est -> GT transform) and mesh_gt_frame.ply (``mesh`` moved by it)."""
    if align is None:
        return
    np.savetxt(run / "alignment.txt", align, fmt="%.9f",
               header="4x4 rigid transform from the estimate's world frame to the ground truth's (camera positions and axes)")
    if mesh is not None and len(mesh.faces):
        m = mesh.copy()
        m.apply_transform(align)
        ev.save_mesh_ply(run / "mesh_gt_frame.ply", m)


def summary(metrics: dict) -> str:
    """One line of the headline figures of ``metrics``."""
    parts = []
    if "ate" in metrics:
        parts.append(f"ATE RMSE {metrics['ate']['rmse_cm']:.2f} cm")
    if "rpe" in metrics:
        parts.append(f"RPE {metrics['rpe']['trans_rmse_cm']:.2f} cm / {metrics['rpe']['rot_rmse_deg']:.2f} deg")
    if "mesh" in metrics:
        m = metrics["mesh"]
        parts.append(f"mesh accuracy {m['accuracy_cm']:.2f} cm, completion {m['completion_cm']:.2f} cm, "
                     f"completion ratio {m['completion_ratio_pct']:.1f} %")
    if metrics.get("depth_l1", {}).get("mean_cm") is not None:
        parts.append(f"depth L1 {metrics['depth_l1']['mean_cm']:.2f} cm")
    return "; ".join(parts) if parts else "no ground truth to score against"
