"""The ``plgslam`` command (also ``python -m plgslam``): run | eval.

Every error it can anticipate (bad arguments, settings, data, checkpoints, run folders, a full
disk) is one line on stderr and a non-zero exit status; ``--debug`` shows the traceback.
"""
from __future__ import annotations

import argparse
import math
import sys

EXAMPLES = """examples:
  plgslam run demo --out runs/demo                      # the built-in synthetic scene
  plgslam run data/tum_fr3_teddy --out runs/teddy --config real_depth   # preset for Kinect-like depth
  plgslam run data/replica/room0 --out runs/room0 --config my.yaml --frames 200
  plgslam run data/replica/room0 --out runs/room0 --resume               # continue a stopped run
  plgslam eval runs/room0 --points 2000000                # GT mesh found beside the Replica scene
"""


def _number(kind, low: float, strict: bool):
    """An argparse type: a finite ``kind`` > ``low`` (``strict``) or >= ``low``."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if not math.isfinite(v) or (v <= low if strict else v < low):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low:g}"
                                             f"{' and finite' if kind is float else ''}, got {text}")
        return v
    parse.__name__ = kind.__name__
    return parse


positive_int, count_or_zero, positive_float = _number(int, 0, True), _number(int, 0, False), _number(float, 0, True)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage stays in --help)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _run(args) -> int:
    from .runner import run_to_folder
    opts = {}
    if args.stride is not None:
        opts["stride"] = args.stride
    if args.resize is not None:
        opts["resize"] = args.resize
    if args.skip_bad_frames:
        opts["on_bad_frame"] = "skip"
    if args.data == "demo" and (args.demo_frames is not None or not args.resume):
        opts.update(n_frames=args.demo_frames or 100)
    try:
        run_to_folder(args.data, args.out, args.config, args.set or [], quiet=args.quiet, max_frames=args.frames,
                      dataset_options=opts, checkpoint_every=args.checkpoint_every, resume=args.resume,
                      overwrite=args.overwrite, verbose=args.verbose,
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


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .config import preset_names
    p = _Parser(prog="plgslam", description="Neural RGB-D SLAM (PLGSLAM).",
                                epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"plgslam {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run SLAM on a dataset folder or 'demo'", epilog=EXAMPLES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("data", help="dataset folder (TUM, Replica, ScanNet, 7-Scenes, Azure, generic) or 'demo'")
    r.add_argument("--out", required=True, help="run folder to write (empty, or see --resume and --overwrite)")
    r.add_argument("--config", help="YAML config file (may use inherit_from), or a packaged preset: "
                   f"{', '.join(preset_names())}; with --resume, applied on top of the run's config")
    r.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="config overrides, e.g. --set mapping.iters=20 tracking.iters=5 (repeatable)")
    r.add_argument("--frames", type=positive_int, help="process at most this many frames")
    r.add_argument("--stride", type=positive_int, help="use every n-th frame")
    r.add_argument("--skip-bad-frames", action="store_true",
                   help="skip unreadable frames with a warning (counted in metrics.json) instead of stopping")
    r.add_argument("--resize", type=positive_float, metavar="FACTOR", help="scale the images (and intrinsics), e.g. 0.5")
    r.add_argument("--demo-frames", type=positive_int, help="length of the synthetic demo sequence (default 100)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    r.add_argument("--viewer", nargs="?", const="live", metavar="FILE.rrd",
                   help="stream to the rerun viewer (pip install plgslam[viz]); with a file, record to it instead")
    r.add_argument("-v", "--verbose", action="store_true", help="also the periodic progress lines of log.txt on stderr")
    r.add_argument("--checkpoint-every", type=count_or_zero, default=25, metavar="N",
                   help="checkpoint every N frames and after the last (0: only on Ctrl-C or an error)")
    which = r.add_mutually_exclusive_group()
    which.add_argument("--resume", action="store_true", help="continue the stopped run in --out from its checkpoint")
    which.add_argument("--overwrite", action="store_true",
                       help="--out may hold an earlier run: its files are removed first")
    r.set_defaults(fn=_run)
    e = sub.add_parser("eval", help="score a finished run folder again (metrics.json, alignment.txt, mesh_gt_frame.ply)")
    e.add_argument("run", help="run folder")
    e.add_argument("--gt-mesh", metavar="M", help="GT mesh (default: the dataset's; Replica ../<scene>_mesh.ply, "
                   "ScanNet *_vh_clean_2.ply)")
    e.add_argument("--gt-traj", metavar="T", help="GT trajectory, TUM format (default: the dataset's)")
    e.add_argument("--points", type=int, default=1_000_000, metavar="N", help="sample points per mesh")
    e.add_argument("--quiet", action="store_true", help="no progress output")
    e.set_defaults(fn=_eval)
    for s in (r, e):
        s.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return p


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (an OSError as 'file: reason')."""
    if isinstance(e, OSError) and e.strerror and e.filename and type(e).__str__ is OSError.__str__:
        text = f"{e.filename}: {e.strerror}"
    else:
        text = str(e) or type(e).__name__
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, RuntimeError, OSError) as e:    # config, data, checkpoint, run folder, disk, device
        if args.debug:
            raise
        print(f"plgslam {args.cmd}: error: {_one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
