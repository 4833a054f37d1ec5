"""The paper's ablation (joint encoding, progressive submaps, local-to-global BA) on the
synthetic multi-room scene or a dataset folder: one SLAM run per setting, then a table.

    python -m benchmarks.ablation --frames 150 --out benchmarks/results/ablation.json [--parallel]
    python -m benchmarks.ablation --data ../shared/data/tum_fr3_teddy --resize 0.5 \
        --out benchmarks/results/ablation-cpu-teddy320.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

SETTINGS = {
    "full": [],
    "no_joint_encoding": ["field.joint_encoding=false"],
    "no_submaps": ["submaps.enabled=false"],
    "no_global_ba": ["global_ba.enabled=false"],
    "no_ba_terms": ["global_ba.warp_color=0", "global_ba.warp_depth=0", "global_ba.reprojection=0"],
}


def command(name: str, frames: int, out: pathlib.Path, extra: list[str], data: str = "demo",
            resize: float | None = None) -> list[str]:
    length = ["--demo-frames", str(frames)] if data == "demo" else ["--frames", str(frames)]
    scale = [] if resize is None else ["--resize", str(resize)]
    return [sys.executable, "-m", "plgslam", "run", data, "--out", str(out / name), "--quiet", "--overwrite",
            *length, *scale, "--set", *SETTINGS[name], *extra]


def table(results: dict) -> str:
    rows = ["| setting | ATE RMSE [cm] | ATE mean [cm] | acc. [cm] | comp. [cm] | comp. ratio [%] | s/frame |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, m in results.items():
        if "error" in m:
            rows.append(f"| {name} | failed: {m['error'][:60]} | | | | | |")
            continue
        a, me, spf = m.get("ate", {}), m.get("mesh", {}), m.get("seconds_per_frame", {})
        rows.append(f"| {name} | {a.get('rmse_cm', float('nan')):.2f} | {a.get('mean_cm', float('nan')):.2f} | "
                    f"{me.get('accuracy_cm', float('nan')):.2f} | {me.get('completion_cm', float('nan')):.2f} | "
                    f"{me.get('completion_ratio_pct', float('nan')):.1f} | {sum(spf.values()):.2f} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="demo", help="'demo' (the synthetic scene) or a dataset folder")
    p.add_argument("--frames", type=int, default=150, help="frames to run (the demo is rendered this long)")
    p.add_argument("--resize", type=float, help="scale the images (and intrinsics), e.g. 0.5")
    p.add_argument("--out", default="benchmarks/results/ablation.json")
    p.add_argument("--runs", default="runs/ablation", help="folder for the run folders")
    p.add_argument("--parallel", action="store_true", help="start all settings at once (one GPU is enough)")
    p.add_argument("--only", nargs="*", default=list(SETTINGS))
    p.add_argument("--set", nargs="*", default=[], help="overrides applied to every setting")
    args = p.parse_args(argv)
    runs = pathlib.Path(args.runs)
    t0 = time.time()
    procs = {}
    for name in args.only:
        cmd = command(name, args.frames, runs, args.set, args.data, args.resize)
        procs[name] = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        if not args.parallel:
            procs[name].wait()
    results = {}
    for name, proc in procs.items():
        _, err = proc.communicate()
        path = runs / name / "metrics.json"
        results[name] = json.loads(path.read_text()) if proc.returncode == 0 and path.is_file() \
            else {"error": (err or "").strip().splitlines()[-1:] and err.strip().splitlines()[-1] or "failed"}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"data": args.data, "frames": args.frames, "resize": args.resize, "overrides": args.set,
                               "wall_s": time.time() - t0, "results": results}, indent=2))
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
