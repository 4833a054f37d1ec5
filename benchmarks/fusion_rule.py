"""Issue #8: how the submap fusion rule changes the mesh, on the multi-room tour.

Runs the full system (or loads its checkpoint), then meshes the same maps three ways and scores
each (plgslam.runner.evaluate): the fusion as configured (a submap that saw no surface near a
point weighs ``submaps.unseen_weight`` = 1e-3 of its IDW weight), plain IDW
(``unseen_weight=1``), and every submap alone. ``--single`` adds the single-map run.

    python -m benchmarks.fusion_rule --frames 450 --size 80x60 --single \\
        --out benchmarks/results/fusion-rule-cpu-450.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time


def score(slam, dataset, mesh) -> dict:
    from benchmarks.slam_runs import evaluate_state
    m = evaluate_state(slam, dataset, mesh)
    return {"ate_rmse_cm": m["ate"]["rmse_cm"], **m.get("mesh", {}), "mesh_faces": m["mesh_faces"]}


def run_or_load(path: pathlib.Path, dataset, overrides: list[str]):
    """The SLAM after every frame of ``dataset``: loaded from ``path`` or run and saved there."""
    from plgslam.slam import SLAM
    if path.is_file():
        return SLAM.load(path, [o for o in overrides if o.startswith("device=")]), 0.0
    slam, t0 = SLAM(overrides=overrides), time.perf_counter()
    slam.run(dataset)
    wall = time.perf_counter() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    slam.save(path)
    return slam, wall


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=450)
    p.add_argument("--size", default="80x60", help="rendered image size WxH")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--single", action="store_true", help="also run and score the single-map system")
    p.add_argument("--runs", default="runs/fusion_rule", help="checkpoints (reused when present)")
    p.add_argument("--out", default="benchmarks/results/fusion-rule.json")
    args = p.parse_args(argv)
    from plgslam.datasets import SyntheticScene
    w, h = (int(v) for v in args.size.lower().split("x"))
    dataset = SyntheticScene(seed=0, width=w, height=h, n_frames=args.frames)
    runs, dev = pathlib.Path(args.runs), f"device={args.device}"
    slam, wall = run_or_load(runs / f"full-{args.frames}-{args.size}.pt", dataset, [dev])
    base = slam.submaps.cfg
    out = {"frames": args.frames, "size": args.size, "submaps": len(slam.submaps), "full_wall_s": wall,
           "events": [[f, e, s] for f, e, s in slam.events], "rows": {}}
    for name, unseen in (("fused, unseen_weight=1e-3 (default)", base.unseen_weight), ("fused, plain IDW", 1.0)):
        slam.submaps.cfg = dataclasses.replace(base, unseen_weight=unseen)
        out["rows"][name] = score(slam, dataset, slam.mesh())
    slam.submaps.cfg = base
    for i in range(len(slam.submaps)):
        out["rows"][f"submap {i} alone"] = score(slam, dataset, slam.mesh(submap=i))
    if args.single:
        one, _ = run_or_load(runs / f"single-{args.frames}-{args.size}.pt", dataset, [dev, "submaps.enabled=false"])
        out["rows"]["single map (submaps.enabled=false)"] = score(one, dataset, one.mesh())
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(out, indent=2))
    print("| mesh | ATE RMSE [cm] | acc. [cm] | comp. [cm] | comp. ratio [%] | faces |\n| --- | --- | --- | --- | --- | --- |")
    for name, r in out["rows"].items():
        print(f"| {name} | {r['ate_rmse_cm']:.2f} | {r.get('accuracy_cm', float('nan')):.2f} | "
              f"{r.get('completion_cm', float('nan')):.2f} | {r.get('completion_ratio_pct', float('nan')):.1f} | "
              f"{r['mesh_faces']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
