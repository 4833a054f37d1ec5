"""Issue #8: how the mesh's space rule (``mesh.surface_share``) changes the mesh of the same maps.

Loads SLAM states that ``benchmarks.long_sequence`` keeps (<setting>/final.pt: after the last
frame, before the run's final rounds), meshes each once per ``--shares`` value and scores it
like the run (plgslam.runner.evaluate: the frustum-culled and the observed GT). ``0`` is the rule
before: mesh wherever some submap observed the space (its rays crossed it or ended in it) and a
keyframe saw it; ``0.5`` (the default) needs submaps that saw a surface there to carry at least
half of the fusion.

    python -m benchmarks.mesh_rule RUNS/full/final.pt RUNS/no_submaps/final.pt --layout eight_rooms \\
        --size 80x60 --frames 600 --out benchmarks/results/mesh-rule-cpu-eight-rooms-600.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time


def score(slam, dataset, share: float) -> dict:
    """``slam``'s mesh under ``mesh.surface_share=share``, scored against ``dataset``."""
    from benchmarks.slam_runs import evaluate_state
    cfg = slam.cfg
    slam.cfg = dataclasses.replace(cfg, mesh=dataclasses.replace(cfg.mesh, surface_share=share))
    try:
        t0 = time.perf_counter()
        mesh = slam.mesh()
        mesh_s = time.perf_counter() - t0
    finally:
        slam.cfg = cfg
    m = evaluate_state(slam, dataset, mesh)
    return {"ate_rmse_cm": m["ate"]["rmse_cm"], "mesh": m.get("mesh"), "mesh_observed": m.get("mesh_observed"),
            "mesh_faces": m["mesh_faces"], "mesh_s": round(mesh_s, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("states", nargs="+", help="SLAM states (e.g. <runs>/<setting>/final.pt)")
    p.add_argument("--layout", default="four_rooms", help="the runs' SyntheticScene layout")
    p.add_argument("--size", default="80x60", help="the runs' frame size WxH")
    p.add_argument("--frames", type=int, default=600, help="the runs' frame count")
    p.add_argument("--seed", type=int, default=0, help="the runs' scene seed")
    p.add_argument("--shares", type=float, nargs="+", default=[0.0, 0.5], help="mesh.surface_share values")
    p.add_argument("--out", default="benchmarks/results/mesh-rule.json")
    args = p.parse_args(argv)
    from benchmarks.harness import git_commit
    from plgslam.datasets import SyntheticScene
    from plgslam.slam import SLAM
    w, h = (int(v) for v in args.size.lower().split("x"))
    dataset = SyntheticScene(seed=args.seed, layout=args.layout, width=w, height=h, n_frames=args.frames)
    out = {"layout": args.layout, "size": args.size, "frames": args.frames, "commit": git_commit(), "rows": {}}
    print("| state | mesh.surface_share | acc. [cm] | comp. [cm] | comp. ratio [%] | observed comp. ratio [%] | faces |\n"
          "| --- | ---: | ---: | ---: | ---: | ---: | ---: |", flush=True)
    for path in args.states:
        slam = SLAM.load(path, ["device=cpu"])
        key = "/".join(pathlib.Path(path).parts[-2:])
        for share in args.shares:
            r = out["rows"].setdefault(key, {})[str(share)] = score(slam, dataset, share)
            m, o = r["mesh"] or {}, r["mesh_observed"] or {}
            print(f"| {key} | {share:g} | {m.get('accuracy_cm', float('nan')):.2f} | {m.get('completion_cm', float('nan')):.2f} | "
                  f"{m.get('completion_ratio_pct', float('nan')):.1f} | {o.get('completion_ratio_pct', float('nan')):.1f} | "
                  f"{r['mesh_faces']} |", flush=True)
        pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
