"""Issue #8: where the observed surface a SLAM state's mesh misses lies, relative to the submaps.

    python -m benchmarks.missed_surface RUNS/full/final.pt --layout eight_rooms --size 80x60 --frames 600

Samples the GT mesh, keeps the points the frames' depth observed (as ``mesh_observed`` does), and
takes those farther than 5 cm from the state's mesh. For each, every frame that observed it and that
frame's active submap (at its final box): was the point ever inside the active box when seen, how far
(Chebyshev) from the active submap's centre, and did any submap mark it seen. Then, at the missed points,
the fusion itself: its |SDF| (truncation units), the share the mesh rule masks out (surface share below
``mesh.surface_share``), which submap carries the largest weight (with the frame it was allocated at), and
the share each submap saw as surface (seen weight above 1/2).
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch


def missed_surface(slam, dataset, n_points: int = 200000, threshold: float = 0.05) -> dict:
    from scipy.spatial import cKDTree

    from plgslam import eval as ev
    from plgslam.eval.mesh import frustum_mask, observed_mask, sample_points
    P = slam.trajectory()
    n = len(P)
    gt = np.asarray(dataset.gt_poses())[:n]
    a = ev.ate(P, gt)
    mesh = slam.mesh()
    mesh.apply_transform(a["transform"])                         # the GT frame
    pg = sample_points(dataset.gt_mesh(), n_points, 1)
    pg = pg[frustum_mask(pg, gt, dataset.intrinsics, (0.0, 10.0))]
    depths = [dataset[i].depth for i in range(n)]
    pg = pg[observed_mask(pg, gt, dataset.intrinsics, depths, threshold, (0.0, 10.0))]
    miss = pg[cKDTree(sample_points(mesh, n_points, 0)).query(pg)[0] > threshold]
    back = np.linalg.inv(a["transform"])
    x = miss @ back[:3, :3].T + back[:3, 3]                      # the SLAM frame, where the boxes are
    subs = slam.submaps.submaps
    lo = np.stack([s.field.lo.cpu().numpy() for s in subs]); hi = np.stack([s.field.hi.cpu().numpy() for s in subs])
    centre = np.stack([s.centre.numpy() for s in subs])
    active = np.zeros(n, int)
    for f, e, m in sorted(slam.events):
        if e in ("allocated", "reactivated"):
            active[f:] = m
    inside, cheb = np.zeros(len(x), bool), np.full(len(x), np.inf)
    for i in range(n):
        o = observed_mask(miss, gt[i:i + 1], dataset.intrinsics, [depths[i]], threshold, (0.0, 10.0))
        k, q = active[i], x[o]
        inside[o] |= ((q >= lo[k]) & (q <= hi[k])).all(-1)
        cheb[o] = np.minimum(cheb[o], np.abs(q - centre[k]).max(-1))
    xt = torch.tensor(x, dtype=torch.float32)
    with torch.no_grad():
        fused = slam.submaps.fused()
        seen = fused.is_seen(xt).numpy()
        sdf = fused.sdf(xt).abs().numpy()
        share = slam.cfg.mesh.surface_share
        masked = (fused.surface_share(xt) < share if share > 0 else ~fused.is_observed(xt)).numpy()
        w, inside_any = fused.weights(xt)
        top = torch.where(inside_any, w.argmax(-1), len(subs)).numpy()      # len(subs): in no box
        seen_by = [float((f.seen_weight(xt) > 0.5).float().mean()) for f in fused.fields]
    slam.submaps.release()
    born = {m: f for f, e, m in slam.events if e == "allocated"}
    return {"observed_points": len(pg), "missed_pct": 100 * len(miss) / len(pg),
            "missed_never_in_active_box_pct": 100 * float((~inside).mean()),
            "missed_never_seen_by_a_submap_pct": 100 * float((~seen).mean()),
            "missed_chebyshev_from_active_centre_m_q10_25_50_75_90": np.quantile(cheb, [.1, .25, .5, .75, .9]).round(2).tolist(),
            "active_box_reach_m": slam.cfg.submaps.size / 2 + slam.cfg.submaps.max_margin,
            "missed_fused_abs_sdf_trunc_q25_50_75": np.quantile(sdf, [.25, .5, .75]).round(3).tolist(),
            "missed_masked_by_mesh_rule_pct": 100 * float(masked.mean()),
            "missed_by_dominant_submap_pct_and_in_no_box": (100 * np.bincount(top, minlength=len(subs) + 1) / len(x)).round(1).tolist(),
            "submap_allocated_at_frame": [born.get(m) for m in range(len(subs))],
            "missed_seen_by_each_submap_pct": [round(100 * v, 1) for v in seen_by]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("states", nargs="+")
    p.add_argument("--layout", default="eight_rooms")
    p.add_argument("--size", default="80x60")
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--seed", type=int, default=0, help="the runs' scene seed")
    p.add_argument("--out", help="JSON of the figures, one entry per state")
    a = p.parse_args(argv)
    from plgslam.datasets import SyntheticScene
    from plgslam.slam import SLAM
    w, h = (int(v) for v in a.size.lower().split("x"))
    dataset = SyntheticScene(seed=a.seed, layout=a.layout, width=w, height=h, n_frames=a.frames)
    out = {}
    for path in a.states:
        out[path] = missed_surface(SLAM.load(path, ["device=cpu"]), dataset)
        print(path, json.dumps(out[path]), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
