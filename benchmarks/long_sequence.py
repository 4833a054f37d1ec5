"""Issue #8: the full system and the ablation rows on a long multi-room synthetic sequence.

The sequence is the default SyntheticScene tour (four rooms, about 440-470 frames a round):
1500 frames go round about three times, leaving and re-entering every room. ``--layout
eight_rooms`` takes two rows of four rooms instead (12.0-14.4 x 6.0-7.2 m, about 960-990 frames
a round), several submap boxes across: 1500 frames go round about 1.5 times. Each setting runs
in its own process, one after the other, and records ATE (mean, RMSE), mesh accuracy,
completion and completion ratio (plgslam.runner.evaluate), seconds per frame, and the peak GPU
memory (torch.cuda.max_memory_allocated) and peak RSS of the frames up to 25 %, 25-50 % and
50-100 % of the run (each segment's peaks reset at its start; 'mesh' is the final meshing and
evaluation).

    python -m benchmarks.long_sequence --device cuda --frames 1500 --out benchmarks/results/long-sequence.json
    python -m benchmarks.long_sequence --device cpu --frames 12 --size 80x60 --set mapping.iters=5   # smoke test

A run longer than one sitting: ``--stop-after S`` stops cleanly after S seconds (checkpoint
in ``--runs``/<setting>/, also after the last frame, so a run killed during its evaluation
resumes there), ``--resume`` continues it and skips settings already finished. A finished
setting keeps its last state as <setting>/final.pt. On a GPU machine whose commands are time-limited,
``bash benchmarks/gpu/phases.sh long`` again and again resumes it (its checkpoints live outside the
repository, in /root/runs).
"""
from __future__ import annotations

import argparse
import math
import os
import pathlib
import subprocess
import sys
import time
from collections import Counter

from benchmarks.ablation import SETTINGS
from benchmarks.slam_runs import (
    MemoryMeter,
    evaluate_run,
    paper_table,
    read_json,
    write_json,
)
from plgslam.config import load_config

ROWS = ["full", "no_submaps", "no_global_ba", "no_joint_encoding"]
#: the ablation's settings and variants of the full system tried against them
VARIANTS = {**SETTINGS,
            "own_window": ["submaps.shared_window=false"],      # local BA on the active submap's keyframes only
            "short_submap_init": ["submaps.init_iters=60", "submaps.init_frames=4"],
            "no_inherit": ["submaps.inherit=false"],            # a new submap starts from random features and decoders
            "spill": ["submaps.spill=true"],                   # frozen submaps not in use live in files (default)
            "no_spill": ["submaps.spill=false"]}               # frozen submaps wait in host memory
FRACTIONS = (0.25, 0.5, 1.0)


class _Stop(Exception):
    """Raised from the progress callback when the time budget is spent."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=1500)
    p.add_argument("--size", default="320x240", help="rendered image size WxH")
    p.add_argument("--resize", type=float, help="scale the rendered images (and intrinsics) by this factor")
    p.add_argument("--seed", type=int, default=0, help="the scene's seed")
    p.add_argument("--layout", default="four_rooms", choices=["four_rooms", "six_rooms", "eight_rooms"],
                   help="the scene: two rows of 2, 3 or 4 rooms (a round of about 460, 710 or 970 frames)")
    p.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    p.add_argument("--only", nargs="+", default=ROWS, choices=list(VARIANTS))
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every setting")
    p.add_argument("--out", default="benchmarks/results/long-sequence.json")
    p.add_argument("--runs", default="runs/long_sequence", help="per-setting folders (checkpoints, row JSON)")
    p.add_argument("--stop-after", type=float, metavar="S", help="stop cleanly after S seconds in all")
    p.add_argument("--resume", action="store_true", help="continue stopped settings, skip finished ones")
    p.add_argument("--checkpoint-every", type=int, default=250, metavar="N")
    p.add_argument("--parallel", action="store_true",
                   help="run the settings side by side (one process each, the CPU threads shared out); "
                        "the timings then include their contention, the memory peaks stay per process")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    return p


def make_dataset(args):
    from plgslam.datasets import SyntheticScene
    w, h = (int(v) for v in args.size.lower().split("x"))
    opts = {} if args.resize is None else {"resize": args.resize}
    return SyntheticScene(seed=args.seed, layout=args.layout, width=w, height=h,
                          n_frames=args.frames, **opts)


def segment_ends(n: int) -> dict[int, float]:
    """Frame count at which each memory segment ends -> its fraction (25 %, 50 %, 100 % of ``n``;
    the larger one where two fall on the same frame)."""
    return {max(1, math.ceil(f * n)): f for f in FRACTIONS}


def spill_counts(sm) -> dict:
    """The spill files written and read back so far in this process, and the seconds each took."""
    return {"writes": sm.spilled, "write_s": sm.spill_s, "reads": sum(s.reads for s in sm.submaps),
            "read_s": sum(s.read_s for s in sm.submaps)}


# ---- one setting, in its own process ---------------------------------------------------------

def run_setting(name: str, args) -> dict:
    """Run (or continue) setting ``name``; returns its row (also written to runs/<name>/row.json)."""
    import numpy as np
    import torch

    from plgslam import eval as ev
    from plgslam.slam import SLAM

    folder = pathlib.Path(args.runs) / name
    folder.mkdir(parents=True, exist_ok=True)
    ckpt, state_path = folder / "checkpoint.pt", folder / "state.json"
    dataset = make_dataset(args)
    n, gt = len(dataset), dataset.gt_poses()
    overrides = [f"device={args.device}", *VARIANTS[name], *args.set]
    resumed = args.resume and ckpt.is_file() and state_path.is_file()
    slam = SLAM.load(ckpt, [f"device={args.device}"]) if resumed else SLAM(overrides=overrides)
    state = read_json(state_path) if resumed else {"segments": [], "partial": {}, "wall_s": 0.0, "resumed_at": []}
    if resumed:
        state["resumed_at"].append(len(slam.refs))
    meter, ends = MemoryMeter(slam.device), segment_ends(n)
    meter.reset()
    t0 = time.perf_counter()
    deadline = t0 + args.stop_after if args.stop_after else math.inf

    def peaks():
        """This segment's peaks so far, merged with those of the process that was stopped in it."""
        now = meter.peaks()
        return {k: max(v, state["partial"].get(k, -math.inf)) if "peak" in k else v for k, v in now.items()}

    def save():
        """Checkpoint with the segments so far and the current one's peaks."""
        slam.save(ckpt)
        write_json(state_path, {**state, "partial": peaks(), "wall_s": state["wall_s"] + time.perf_counter() - t0})

    def progress(i, total, s):
        if (i + 1) % max(1, n // 10) == 0:
            print(f"[{name}] frame {i + 1}/{n}  {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        if i + 1 in ends:
            rec = {"frames": i + 1, "fraction": ends[i + 1], **peaks(),
                   "wall_s": state["wall_s"] + time.perf_counter() - t0,
                   "ate_rmse_cm_so_far": ev.ate(s.trajectory(), gt[:i + 1])["rmse_cm"] if i > 0 else 0.0,
                   **({"spill": spill_counts(slam.submaps)} if slam.submaps.cfg.spill else {})}
            state["segments"].append(rec)
            state["partial"] = {}
            meter.reset()
        if (i + 1 == n or time.perf_counter() > deadline    # the last frame too: a resume then only evaluates
                or args.checkpoint_every and (i + 1) % args.checkpoint_every == 0):
            save()
        if i + 1 < n and time.perf_counter() > deadline:
            raise _Stop

    try:
        result = slam.run(dataset, progress=progress)
    except _Stop:
        row = {"incomplete": True, "frames_done": len(slam.refs), "frames_total": n, "overrides": overrides}
        write_json(folder / "row.json", row)
        return row
    state["wall_s"] += time.perf_counter() - t0
    metrics = evaluate_run(result, dataset, slam)
    state["segments"].append({"frames": n, "fraction": "mesh", **meter.peaks()})
    metrics.update(overrides=overrides, memory=state["segments"], wall_s=state["wall_s"],
                   resumed_at=state["resumed_at"], submaps=len(slam.submaps), mode=slam.mode,
                   device_name=torch.cuda.get_device_name(slam.device) if slam.device.type == "cuda" else "cpu",
                   trajectory_finite=bool(np.isfinite(result.poses).all()))
    metrics["events"] = dict(Counter(e for _, e, _ in slam.events))
    sm = slam.submaps
    if sm.cfg.spill:
        metrics["spill"] = {**spill_counts(sm), "counted_from_frame": (state["resumed_at"] or [0])[-1]}
    write_json(folder / "row.json", metrics)
    ckpt.replace(folder / "final.pt")         # the state after the last frame
    state_path.unlink(missing_ok=True)
    return metrics


# ---- the driver --------------------------------------------------------------------------------

def _memory_cell(m: dict, fraction: float, key: str) -> str:
    v = next((s.get(key) for s in m.get("memory", []) if s["fraction"] == fraction), None)
    return "-" if v is None or math.isnan(v) else f"{v:.0f}"


def table(results: dict) -> str:
    spf = lambda m: f"{sum(m.get('seconds_per_frame', {}).values()):.3f}"
    extra = [("s/frame", spf)]
    for f in FRACTIONS:
        extra.append((f"GPU peak {int(f * 100)}% [MiB]", lambda m, f=f: _memory_cell(m, f, "gpu_peak_mb")))
    for f in FRACTIONS:
        extra.append((f"RSS peak {int(f * 100)}% [MiB]", lambda m, f=f: _memory_cell(m, f, "rss_peak_mb")))
    for f in FRACTIONS:                                          # what the run keeps on the GPU between frames
        extra.append((f"GPU held {int(f * 100)}% [MiB]", lambda m, f=f: _memory_cell(m, f, "gpu_mb")))
    return paper_table(results, extra)


def _start_worker(name: str, argv: list, args, start: float, side_by_side: int) -> subprocess.Popen:
    """Start setting ``name``'s worker process (its share of the CPU threads when side by side)."""
    cmd = [sys.executable, "-m", "benchmarks.long_sequence", *argv, "--worker", name]
    if args.stop_after:
        cmd += ["--stop-after", str(max(args.stop_after - (time.perf_counter() - start), 1.0))]
    env = dict(os.environ)
    if side_by_side > 1:
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // side_by_side))
    print(f"[long_sequence] {name}: {' '.join(VARIANTS[name]) or 'defaults'}", file=sys.stderr, flush=True)
    (pathlib.Path(args.runs) / name / "row.json").unlink(missing_ok=True)
    return subprocess.Popen(cmd, env=env)


def _finished(row: dict) -> bool:
    return bool(row) and not row.get("incomplete") and "error" not in row


def _finished_rows(args) -> dict:
    """Rows whose worker finished but whose parent was stopped before it recorded them in --out."""
    rows = {name: read_json(pathlib.Path(args.runs) / name / "row.json") for name in args.only}
    return {name: row for name, row in rows.items() if _finished(row)}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.worker:
        try:
            run_setting(args.worker, args)
        except Exception as e:
            write_json(pathlib.Path(args.runs) / args.worker / "row.json", {"error": f"{type(e).__name__}: {e}"})
            raise
        return 0
    import torch

    from benchmarks.harness import machine
    out = read_json(args.out) if args.resume else {}
    results = out.get("results", {})
    if args.resume:
        results.update(_finished_rows(args))
    record = {"frames": args.frames, "size": args.size, "resize": args.resize, "seed": args.seed, "layout": args.layout,
              "slam_seed": load_config(overrides=args.set).seed,      # "seed" is the scene's
              "overrides": args.set, "machine": machine(torch.device(args.device))}
    todo = [name for name in args.only if not (args.resume and _finished(results.get(name, {})))]
    start = time.perf_counter()
    for batch in ([todo] if args.parallel else [[name] for name in todo]):
        procs = {name: _start_worker(name, argv, args, start, len(batch)) for name in batch}
        for name, proc in procs.items():
            rc = proc.wait()
            row_path = pathlib.Path(args.runs) / name / "row.json"
            results[name] = read_json(row_path) or {"error": f"exit code {rc} (see the log above)"}
            row_path.unlink(missing_ok=True)
            write_json(args.out, {**record, "results": results})
        stopped = [name for name in batch if results[name].get("incomplete")]
        if stopped:
            print(f"[long_sequence] stopped in {', '.join(stopped)}; continue with the same command plus --resume",
                  file=sys.stderr)
            break
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
