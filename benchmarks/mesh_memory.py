"""Issue #8: the memory and time of meshing a run with several submaps.

Loads a saved state (``SLAM.save``) with ``submaps.spill=true``, so the frozen submaps start in
their files, and meshes it once, in this process alone: ``--mode streamed`` with :meth:`SLAM.mesh`
(the submaps blended one at a time, :class:`plgslam.submaps.StreamedBlend`), ``--mode at-once``
with every submap fused at once (:class:`plgslam.submaps.FusedField`, what :meth:`SLAM.mesh` did
before). Reports the seconds, the peak RSS before and after, and the submap reads. One mode per
process, since the peak RSS of a process only grows.

    python -m benchmarks.mesh_memory STATE.pt --mode streamed --out streamed.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import resource
import sys
import time


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def mesh_at_once(slam):
    """The mesh of every submap fused at once (the rule of :meth:`SLAM.mesh` before b8f4228)."""
    import torch

    from plgslam.mesh import extract_mesh, visible
    with torch.no_grad():
        f = slam.submaps.fused()
        lo = torch.stack([m.lo for m in f.fields]).min(0).values
        hi = torch.stack([m.hi for m in f.fields]).max(0).values
        tr = slam.cfg.field.truncation
        return extract_mesh(f.sdf, lambda p: f(p)[1], lo, hi, slam.cfg.mesh.voxel,
                            lambda p: visible(f, p, slam.keyframes, tr, slam.cfg.mesh.surface_share, slam.device))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("state", type=pathlib.Path, help="a checkpoint or final state written by SLAM.save")
    p.add_argument("--mode", choices=("streamed", "at-once"), required=True)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=pathlib.Path, help="write the result JSON here")
    args = p.parse_args(argv)
    if not args.state.is_file():
        p.error(f"state: no such file {args.state}")
    import torch

    from plgslam.slam import SLAM
    torch.set_num_threads(args.threads)
    slam = SLAM.load(args.state, overrides=["submaps.spill=true"])
    before = _peak_mib()
    t0 = time.perf_counter()
    mesh = slam.mesh() if args.mode == "streamed" else mesh_at_once(slam)
    row = {"mode": args.mode, "state": str(args.state), "submaps": len(slam.submaps), "faces": len(mesh.faces),
           "seconds": round(time.perf_counter() - t0, 1), "rss_peak_before_mib": round(before),
           "rss_peak_mib": round(_peak_mib()), "submap_reads": sum(s.reads for s in slam.submaps.submaps),
           "threads": args.threads}
    print(json.dumps(row))
    if args.out:
        args.out.write_text(json.dumps(row, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
