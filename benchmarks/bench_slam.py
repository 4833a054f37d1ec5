"""End-to-end SLAM speed: frame processing time (FPT), step times, memory, accuracy.

    python -m benchmarks.bench_slam --data demo --frames 200 --resize 640x480 --schedule paper \
        --device cuda --out benchmarks/results/slam-cuda.json

Loads the frames first, then runs the whole SLAM frame by frame (the device synchronised
after each frame) and reports FPT mean/median with tracking, mapping and global BA apart,
iterations per second, peak GPU memory and process memory (the loaded frames included,
``preloaded_frames_mb``) at 25/50/100 % of the run, and ATE. Then it times single
optimisation steps on the final map: one tracking step (rays x samples as the schedule) and
one mapping step, each as the difference of a long and a short call of the real code path
divided by the extra iterations (CUDA events on a GPU). ``--schedule`` picks the paper's
Replica setting (tracking 8 x 2000 rays per frame, mapping 15 x 4000 rays every 4th frame)
or our defaults; ``--profile`` adds a torch.profiler table of a few frames.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import resource
import statistics
import sys
import time

import numpy as np
import torch

from . import harness as H

SCHEDULES = {
    "paper": ["tracking.iters=8", "tracking.pixels=2000", "mapping.iters=15", "mapping.pixels=4000",
              "mapping.every=4", "mapping.keyframe_every=4"],
    "default": [],
}


def _rss_mb() -> float:
    """Current resident set size of this process (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def open_data(name: str, frames: int, resize: tuple[int, int] | None):
    from plgslam.datasets import SyntheticScene, open_dataset
    opts = {"resize": resize} if resize else {}
    if name == "demo":
        w, h = resize or (160, 120)
        return SyntheticScene(width=w, height=h, n_frames=frames)
    return open_dataset(name, **opts)


def run_sequence(slam, data, frames: int) -> dict:
    """Run ``frames`` frames; per-frame seconds (total, track, map, global BA) and memory marks.
    The frames are loaded (or rendered) before the clock starts: in threaded mode the mapping
    thread would otherwise work while the next frame loads, outside the timed window."""
    dev = slam.device
    n = min(frames, len(data))
    loaded = [data[i] for i in range(n)]
    preloaded_mb = sum(f.rgb.nbytes + f.depth.nbytes for f in loaded) / 2**20
    marks = {round(n * q) - 1: q for q in (0.25, 0.5, 1.0)}
    per_frame = {k: [] for k in ("total", "track", "map", "global_ba")}
    memory = []
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    start = time.perf_counter()
    for i, fr in enumerate(loaded):
        before = dict(slam.timings)
        H.sync(dev)
        t0 = time.perf_counter()
        slam.track(fr.rgb, fr.depth, fr.timestamp)
        H.sync(dev)
        per_frame["total"].append(time.perf_counter() - t0)
        for k in ("track", "map", "global_ba"):
            per_frame[k].append(slam.timings[k] - before[k])
        if i in marks:
            memory.append({"fraction": marks[i], "frame": i + 1, "rss_mb": _rss_mb(), "peak_rss_mb": _peak_rss_mb(),
                           "gpu_peak_mb": torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None,
                           "gpu_now_mb": torch.cuda.memory_allocated(dev) / 2**20 if dev.type == "cuda" else None,
                           "submaps": len(slam.submaps)})
    t0 = time.perf_counter()
    slam.flush()                          # threaded mode: the frames still queued for mapping
    H.sync(dev)
    return {"frames": n, "per_frame_s": per_frame, "memory": memory, "flush_s": time.perf_counter() - t0,
            "wall_s": time.perf_counter() - start, "preloaded_mb": preloaded_mb}


def summarise(seq: dict, skip: int) -> dict:
    """FPT statistics over frames after the first ``skip`` (warm-up, JIT compiles). In threaded
    mode a frame's 'total' is its tracking plus queueing; the final flush of the mapping queue
    is spread over the frames in 'total_with_flush'."""
    out = {}
    for k, v in seq["per_frame_s"].items():
        v = v[skip:] or v
        out[k] = {"mean_s": statistics.fmean(v), "median_s": statistics.median(v), "max_s": max(v)}
    v = seq["per_frame_s"]["total"][skip:] or seq["per_frame_s"]["total"]
    out["total_with_flush"] = {"mean_s": (sum(v) + seq["flush_s"]) / len(v)}
    return out


def _timed(dev, fn) -> float:
    """Seconds of one call of ``fn`` (CUDA events on a GPU)."""
    if dev.type == "cuda":
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        H.sync(dev)
        a.record()
        fn()
        b.record()
        H.sync(dev)
        return a.elapsed_time(b) / 1e3
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def step_times(slam, data, reps: int = 5, short: int = 4, long: int = 24) -> dict:
    """Median seconds of one tracking (rendering-loss) and one mapping iteration on the final map, measured as
    (time of ``long`` iterations - time of ``short``) / (long - short) through the real calls."""
    dev, fr = slam.device, data[len(slam.refs) - 1]
    rgb, depth = slam.frames.preview(fr.rgb, fr.depth)
    rgb = rgb.float() / 255.0
    T = torch.as_tensor(slam.trajectory()[-1], dtype=torch.float32, device=dev)
    tracker, base_cfg = slam.tracker, slam.tracker.cfg
    window = list(range(max(0, len(slam.keyframes) - slam.cfg.mapping.window), len(slam.keyframes)))
    state = {k: v.detach().clone() for k, v in slam.field.state_dict().items()}

    def track(iters):
        # after a successful odometry the tracker runs refine_iters rendering-loss iterations
        tracker.cfg = dataclasses.replace(base_cfg, iters=iters, refine_iters=iters, max_iters=0)
        return tracker.track(slam.field, rgb, depth, T, slam.max_depth)

    def map_(iters):
        return slam.mapper.run(slam.field, rgb, depth, T, iters, window, slam.max_depth, optimize_poses=True)

    res = {}
    kf_poses = slam.keyframes.poses.clone()
    try:
        for name, fn in (("tracking", track), ("mapping", map_)):
            fn(short), fn(long)                             # warm-up (and CUDA-graph capture)
            diffs = [(_timed(dev, lambda: fn(long)) - _timed(dev, lambda: fn(short))) / (long - short)
                     for _ in range(reps)]
            res[name] = {"median_ms": 1e3 * statistics.median(diffs), "min_ms": 1e3 * min(diffs), "reps": reps}
    finally:
        tracker.cfg = base_cfg
        slam.field.load_state_dict(state)
        slam.keyframes.poses = kf_poses
    res["tracking"]["rays"] = base_cfg.pixels
    res["mapping"]["rays"] = slam.cfg.mapping.pixels
    res["samples_per_ray"] = slam.cfg.render.n_stratified + slam.cfg.render.n_surface
    return res


def profile(slam, data, start: int, frames: int, rows: int = 40) -> str:
    """torch.profiler table (self device time) of ``frames`` frames from ``start``."""
    from torch.profiler import ProfilerActivity, profile as prof
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if slam.device.type == "cuda" else [])
    with prof(activities=acts) as p:
        for i in range(start, min(start + frames, len(data))):
            fr = data[i]
            slam.track(fr.rgb, fr.depth, fr.timestamp)
        slam.flush()                      # threaded mode: their mapping too, and no job left at exit
        H.sync(slam.device)
    key = "self_cuda_time_total" if slam.device.type == "cuda" else "self_cpu_time_total"
    return p.key_averages().table(sort_by=key, row_limit=rows)


def count_syncs(slam, data, i: int) -> int | None:
    """Host-device synchronisations during one frame (torch's sync debug mode; CUDA only)."""
    if slam.device.type != "cuda":
        return None
    import warnings
    fr = data[i]
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            slam.track(fr.rgb, fr.depth, fr.timestamp)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


def table(r: dict) -> str:
    f, st = r["fpt"], r["steps"]
    rows = ["| schedule | mode | backend | card | res | frames | FPT mean [s] | FPT median [s] | track [s] | map [s] | "
            "global BA [s] | track step [ms] | map step [ms] | GPU peak [MB] | RSS peak [MB] | ATE RMSE [cm] |",
            "| " + " | ".join(["---"] * 16) + " |"]
    mem = r["memory"][-1]
    gpu = f"{mem['gpu_peak_mb']:.0f}" if mem["gpu_peak_mb"] is not None else "-"
    rows.append(f"| {r['schedule']} | {r['mode']} | {r['backend']} | {r['machine'].get('card') or r['machine']['cpu']} | "
                f"{r['resolution']} | {r['frames']} | {f['total_with_flush']['mean_s']:.3f} | {f['total']['median_s']:.3f} | "
                f"{f['track']['mean_s']:.3f} | {f['map']['mean_s']:.3f} | {f['global_ba']['mean_s']:.3f} | "
                f"{st['tracking']['median_ms']:.2f} | {st['mapping']['median_ms']:.2f} | {gpu} | "
                f"{mem['peak_rss_mb']:.0f} | {r['ate_rmse_cm']:.2f} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_slam", description=__doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="demo", help="'demo' (synthetic scene) or a dataset folder")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--resize", help="WxH, e.g. 640x480 (the demo renders at this size)")
    p.add_argument("--schedule", choices=sorted(SCHEDULES), default="paper")
    p.add_argument("--backend", default="auto")
    p.add_argument("--device", default="auto")
    p.add_argument("--set", nargs="*", default=[], help="extra config overrides key=value")
    p.add_argument("--skip", type=int, default=5, help="frames left out of the FPT statistics (warm-up)")
    p.add_argument("--profile", type=int, default=0, metavar="N", help="also profile N frames after the run")
    p.add_argument("--out", help="results JSON path")
    args = p.parse_args(argv)
    from plgslam import SLAM
    from plgslam.eval import ate

    resize = tuple(int(v) for v in args.resize.lower().split("x")) if args.resize else None
    data = open_data(args.data, args.frames + max(args.profile, 1) + 1, resize)
    overrides = SCHEDULES[args.schedule] + [f"backend={args.backend}", f"device={args.device}", *args.set]
    slam = SLAM(None, data.intrinsics, overrides=overrides)
    seq = run_sequence(slam, data, args.frames)
    wall = seq["wall_s"]                  # the frames' loading left out
    n = seq["frames"]
    gt = np.asarray(data.gt_poses())[:n] if getattr(data, "has_gt", False) else None
    err = ate(slam.trajectory(), gt)["rmse_cm"] if gt is not None and np.isfinite(gt).all() else float("nan")
    cfg = slam.cfg
    iters = {"tracking_per_s": n * cfg.tracking.iters / max(sum(seq["per_frame_s"]["track"]), 1e-9)}
    graphs = {"enabled": cfg.tracking.cuda_graph, "captures_in_run": slam.tracker.captures,
              "capture_s": slam.tracker.capture_s, "error": slam.tracker.graph_error}
    ba_graphs = {"enabled": cfg.mapping.cuda_graph, "captures_in_run": slam.mapper.captures,
                 "error": slam.mapper.graph_error}
    phases = {k: {"total_s": t, "calls": c, "mean_ms": 1e3 * t / max(c, 1)} for k, (t, c) in slam.phases.items()}
    steps = step_times(slam, data)
    syncs = count_syncs(slam, data, n) if n < len(data) else None   # needs a frame after the run
    result = {
        "schema": "plgslam-bench-slam/1", "machine": H.machine(slam.device), "data": args.data, "resolution": f"{data.intrinsics.width}x{data.intrinsics.height}",
        "schedule": args.schedule, "overrides": overrides, "backend": args.backend, "device": str(slam.device),
        "mode": slam.mode, "frames": n, "wall_s": wall, "fpt": summarise(seq, args.skip), "iterations": iters, "steps": steps,
        "memory": seq["memory"], "preloaded_frames_mb": seq["preloaded_mb"], "syncs_per_frame": syncs, "ate_rmse_cm": err,
        "tracking_failures": len(slam.failures), "submaps": len(slam.submaps), "tracking_graphs": graphs,
        "ba_graphs": ba_graphs, "mapping_phases": phases, "per_frame_s": seq["per_frame_s"],
    }
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2))
    print(table(result))
    print(f"host-device synchronisations in one frame: {syncs if syncs is not None else 'not counted'}; "
          f"tracking graphs: {graphs}; BA graphs: {ba_graphs}")
    print("mapping phases (total s / calls): " + ", ".join(f"{k} {v['total_s']:.2f}/{v['calls']}" for k, v in phases.items()))
    if args.profile:
        if n + 1 < len(data):
            print(profile(slam, data, n + 1, args.profile))
        else:
            print(f"profile: not run, the run used all {len(data)} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
