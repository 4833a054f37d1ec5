"""Issue #8: where a run's mesh is wrong, by room and by submap.

From a state that ``benchmarks.long_sequence`` keeps (<setting>/final.pt: after the last frame,
before the run's final rounds), mesh it (or read a mesh exported from it), align it to the
ground truth by the trajectory's ATE fit, and measure each vertex's distance to samples of the
whole GT surface (no culling: a wall where there is none counts wherever it is). Reports the
share of vertices farther than ``--far``, where they lie (room, 1 m cell), the share of them in
some keyframe's view, and per submap: the shares its box holds, its rays observed and it saw as
surface, and its mean fusion weight there.

    python -m benchmarks.mesh_errors RUNS/full/final.pt --layout eight_rooms --size 80x60 --frames 600 \\
        --out benchmarks/results/mesh-errors-cpu-eight-rooms-600.json

``--observe-keyframes`` first marks each submap's observed space again from its own keyframes
(for states saved before submaps recorded it).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("state", help="a SLAM state (e.g. <runs>/<setting>/final.pt of benchmarks.long_sequence)")
    p.add_argument("--layout", default="four_rooms", help="the run's SyntheticScene layout")
    p.add_argument("--size", default="80x60", help="the run's frame size WxH")
    p.add_argument("--frames", type=int, default=600, help="the run's frame count")
    p.add_argument("--seed", type=int, default=0, help="the run's scene seed")
    p.add_argument("--mesh", help="a PLY exported from this state (skips meshing)")
    p.add_argument("--save-mesh", metavar="PLY", help="write the mesh made here")
    p.add_argument("--voxel", type=float, help="mesh voxel (m; default: the state's mesh.voxel)")
    p.add_argument("--observe-keyframes", action="store_true", help="mark observed space again from the keyframes")
    p.add_argument("--far", type=float, default=0.10, help="a vertex this far (m) from the GT surface is wrong")
    p.add_argument("--samples", type=int, default=400_000, help="GT surface samples")
    p.add_argument("--out", default="benchmarks/results/mesh-errors.json")
    return p


def observe_keyframes(slam, n: int = 20000, seed: int = 0) -> None:
    """Mark each keyframe's rays in the observed grid of the submap it was taken in."""
    import torch
    from plgslam.slam import mark_view
    gen = torch.Generator().manual_seed(seed)
    kf = slam.keyframes
    for i, frame in enumerate(kf.frames):
        mark_view(slam.submaps.submaps[frame.submap].field, kf.image(i)[1], slam.K, kf.poses[i], gen, n)


def per_submap(slam, x) -> list[dict]:
    """For points ``x`` (M, 3) in the SLAM frame: per submap, the shares its box holds, it has
    observed and seen as surface, and its mean fusion weight."""
    import torch
    if len(x) == 0:
        return []
    x = torch.as_tensor(x, dtype=torch.float32)
    fused = slam.submaps.fused(None)
    w, _ = fused._weights(x)
    rows = [{"submap": k, "box_holds": float(f.contains(x).float().mean()),
             "observed": float(f.is_observed(x).float().mean()), "seen": float(f.is_seen(x).float().mean()),
             "mean_weight": float(w[:, k].mean())} for k, f in enumerate(fused.fields)]
    slam.submaps.release()
    return rows


def in_keyframe_view(slam, x) -> float:
    """The share of points ``x`` (M, 3) that the mesh's view mask keeps: inside some keyframe's
    frustum, no deeper than its depth + truncation."""
    import torch
    from plgslam.mesh import seen_mask
    x = torch.as_tensor(x, dtype=torch.float32)
    return float(seen_mask(x, slam.keyframes, slam.cfg.field.truncation).float().mean()) if len(x) else 0.0


def locate(slam, scene, mesh, far: float, samples: int) -> dict:
    """The share of ``mesh``'s vertices farther than ``far`` from the GT surface, and where they lie."""
    import trimesh
    from scipy.spatial import cKDTree
    from plgslam import eval as ev
    A = ev.ate(slam.trajectory(), scene.gt_poses())["transform"]
    pts, _ = trimesh.sample.sample_surface_even(scene.gt_mesh(), samples, seed=0)
    v = trimesh.transform_points(mesh.vertices, A)
    d, _ = cKDTree(pts).query(v)
    bad = d > far
    rooms = scene._room_of(v[bad])
    lo, hi = scene.scene_bounds()
    cells, _, _ = np.histogram2d(v[bad, 0], v[bad, 1], bins=[np.arange(np.floor(lo[0]), hi[0] + 1),
                                                             np.arange(np.floor(lo[1]), hi[1] + 1)])
    return {"vertices": len(v), "faces": len(mesh.faces), "mean_distance_cm": float(d.mean() * 100),
            "share_over_5cm": float((d > 0.05).mean()), f"share_over_{round(far * 100)}cm": float(bad.mean()),
            "far_vertices": int(bad.sum()), "far_in_keyframe_view": in_keyframe_view(slam, mesh.vertices[bad]),
            "far_by_room": {int(r): int((rooms == r).sum()) for r in np.unique(rooms)},
            "far_per_1m_cell_x_rows_y_cols": cells.astype(int).tolist(),
            "cells_start_xy_m": [float(np.floor(lo[0])), float(np.floor(lo[1]))],
            "far_per_submap": per_submap(slam, mesh.vertices[bad])}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import torch
    import trimesh
    from plgslam.datasets import SyntheticScene
    from plgslam.slam import SLAM
    from benchmarks.harness import git_commit
    w, h = (int(s) for s in args.size.lower().split("x"))
    scene = SyntheticScene(seed=args.seed, layout=args.layout, width=w, height=h, n_frames=args.frames)
    slam = SLAM.load(args.state, ["device=cpu"])
    if args.observe_keyframes:
        observe_keyframes(slam)
    t0 = time.perf_counter()
    mesh = trimesh.load(args.mesh, process=False) if args.mesh else slam.mesh(args.voxel)
    mesh_s = time.perf_counter() - t0
    if len(mesh.vertices) == 0:
        print(f"mesh_errors: the mesh of {args.state} is empty: nothing to locate", file=sys.stderr)
        return 1
    if args.save_mesh:
        mesh.export(args.save_mesh)
    out = {"state": args.state, "layout": args.layout, "size": args.size, "frames": args.frames,
           "observe_keyframes": args.observe_keyframes, "far_m": args.far, "mesh_s": round(mesh_s, 1),
           "commit": git_commit(), "torch_threads": torch.get_num_threads(),
           **locate(slam, scene, mesh, args.far, args.samples)}
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: v for k, v in out.items() if k != "far_per_1m_cell_x_rows_y_cols"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
