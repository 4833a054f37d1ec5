"""The ``plgslam`` command: run | eval | bench."""
from __future__ import annotations

import argparse
import sys

EXAMPLES = """examples:
  plgslam run demo --out runs/demo                      # the built-in synthetic scene
  plgslam run data/tum_fr3_teddy --out runs/teddy --config real_depth   # preset for Kinect-like depth
  plgslam run data/replica/room0 --out runs/room0 --config my.yaml --frames 200
  plgslam eval runs/room0 --points 2000000                # GT mesh found beside the Replica scene
  plgslam bench --device cpu --quick
"""


def _run(args) -> int:
    from .runner import run_to_folder
    opts = {}
    if args.stride:
        opts["stride"] = args.stride
    if args.resize:
        opts["resize"] = args.resize
    if args.skip_bad_frames:
        opts["on_bad_frame"] = "skip"
    if args.data == "demo":
        opts.update(n_frames=args.demo_frames)
    try:
        run_to_folder(args.data, args.out, args.config, args.set, quiet=args.quiet, max_frames=args.frames,
                      dataset_options=opts, checkpoint_every=args.checkpoint_every, resume=args.resume,
                      viewer=args.viewer)
    except KeyboardInterrupt:
        print(f"plgslam run: interrupted; continue with: plgslam run {args.data} --out {args.out} --resume",
              file=sys.stderr)
        return 130
    return 0


def _eval(args) -> int:
    import json

    from .progress import Phases
    from .scoring import evaluate_folder, summary
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    m = evaluate_folder(args.run, args.gt_mesh, args.gt_traj, args.points,
                        Phases(args.quiet).callback("evaluation", "step"), log)
    print(json.dumps(m, indent=2))
    log(summary(m))
    return 0


def _bench(args) -> int:
    try:
        from benchmarks.__main__ import main as bench_main   # benchmarks/ of a source checkout
    except ImportError:
        print("plgslam bench: the benchmarks live in the source tree; run it from a checkout of "
              "plgslam (python -m benchmarks)", file=sys.stderr)
        return 2
    return bench_main(["--device", args.device] + (["--quick"] if args.quick else []))


def build_parser() -> argparse.ArgumentParser:
    from .config import preset_names
    p = argparse.ArgumentParser(prog="plgslam", description="Neural RGB-D SLAM (PLGSLAM).",
                                epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run SLAM on a dataset folder or 'demo'", epilog=EXAMPLES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("data", help="dataset folder (TUM, Replica, ScanNet, 7-Scenes, Azure, generic) or 'demo'")
    r.add_argument("--out", required=True, help="run folder to write")
    r.add_argument("--config", help="YAML config file (may use inherit_from), or a packaged preset: "
                   f"{', '.join(preset_names())}")
    r.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. mapping.iters=20")
    r.add_argument("--frames", type=int, help="process at most this many frames")
    r.add_argument("--stride", type=int, help="use every n-th frame")
    r.add_argument("--skip-bad-frames", action="store_true",
                   help="skip unreadable frames with a warning (counted in metrics.json) instead of stopping")
    r.add_argument("--resize", type=float, metavar="FACTOR", help="scale the images (and intrinsics), e.g. 0.5")
    r.add_argument("--demo-frames", type=int, default=100, help="length of the synthetic demo sequence")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument("--viewer", nargs="?", const="live", metavar="FILE.rrd",
                   help="stream to the rerun viewer (pip install plgslam[viz]); with a file, record to it instead")
    r.add_argument("--checkpoint-every", type=int, default=25, metavar="N", help="checkpoint every N frames (0: never)")
    r.add_argument("--resume", action="store_true", help="continue the stopped run in --out from its checkpoint")
    r.set_defaults(fn=_run)
    e = sub.add_parser("eval", help="score a finished run folder again (metrics.json, alignment.txt, mesh_gt_frame.ply)")
    e.add_argument("run", help="run folder")
    e.add_argument("--gt-mesh", metavar="M", help="GT mesh (default: the dataset's; Replica ../<scene>_mesh.ply, "
                   "ScanNet *_vh_clean_2.ply)")
    e.add_argument("--gt-traj", metavar="T", help="GT trajectory, TUM format (default: the dataset's)")
    e.add_argument("--points", type=int, default=1_000_000, metavar="N", help="sample points per mesh")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.set_defaults(fn=_eval)
    b = sub.add_parser("bench", help="kernel microbenchmarks against pure torch")
    b.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    b.add_argument("--quick", action="store_true")
    b.set_defaults(fn=_bench)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        print(f"plgslam {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
