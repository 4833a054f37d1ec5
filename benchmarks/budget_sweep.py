"""Issue #6: teddy's ATE against the optimisation budget, over seeds.

Each (budget, seed) is one ``benchmarks.quality`` run of a teddy case in its own process,
``--jobs`` side by side; the table gives ATE RMSE per seed, their mean and standard deviation,
the median and the worst frame, and the wall time per frame (which includes the contention of
the side-by-side runs). Runs are sequential mode (deterministic for a seed on one machine).

    python -m benchmarks.budget_sweep --device cuda --budgets default track25 map2 both heavy \
        --seeds 0 1 2 --jobs 4 --out benchmarks/results/budget-sweep.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor, as_completed

from benchmarks.slam_runs import write_json

#: the tracking defaults (10 iterations with the SDF terms), spelled out: the base of most budgets
SDF10 = ["tracking.iters=10", "tracking.use_sdf_losses=true"]

#: budget name -> config overrides; every budget but "default" names its tracking in full, so a
#: budget means the same whatever the defaults are
BUDGETS = {
    "default": [],                        # the defaults (now the same as sdf10)
    "sdf10": SDF10,
    "adaptive": [*SDF10, "tracking.max_iters=40"],
    "track25": [*SDF10, "tracking.iters=25", "tracking.pixels=2000"],
    "track40": [*SDF10, "tracking.iters=40"],
    "track40_nosdf": ["tracking.iters=40", "tracking.use_sdf_losses=false"],
    "track20_nosdf": ["tracking.iters=20", "tracking.use_sdf_losses=false"],
    "map1": [*SDF10, "mapping.every=1"],
    "map2": [*SDF10, "mapping.every=2", "mapping.keyframe_every=2"],
    "both": [*SDF10, "tracking.iters=25", "tracking.pixels=2000", "mapping.every=2", "mapping.keyframe_every=2"],
    "heavy": [*SDF10, "tracking.iters=50", "tracking.pixels=3000", "mapping.every=1", "mapping.keyframe_every=2",
              "mapping.iters=30", "mapping.pixels=4000"],
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", choices=["cpu", "cuda"])
    p.add_argument("--case", default="teddy_640", choices=["teddy_320", "teddy_640"])
    p.add_argument("--teddy", help="TUM fr3/teddy folder (benchmarks.quality's default otherwise)")
    p.add_argument("--budgets", nargs="+", default=list(BUDGETS), choices=list(BUDGETS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every run")
    p.add_argument("--jobs", type=int, default=2, help="runs side by side")
    p.add_argument("--frames", type=int, help="at most this many frames (default: all 95)")
    p.add_argument("--out", default="benchmarks/results/budget-sweep.json")
    return p


def run_one(budget: str, seed: int, args, tmp: pathlib.Path) -> dict:
    """One quality run; its metrics dict (or {'error': ...})."""
    out = tmp / f"{budget}-s{seed}.json"
    cmd = [sys.executable, "-m", "benchmarks.quality", "--device", args.device, "--only", args.case,
           "--out", str(out), "--set", "mode=sequential", f"seed={seed}", *BUDGETS[budget], *args.set]
    if args.teddy:
        cmd += ["--teddy", args.teddy]
    if args.frames:
        cmd += ["--frames", str(args.frames)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if not out.is_file():
        return {"error": f"exit code {proc.returncode}: {proc.stderr.strip()[-300:]}"}
    row = json.loads(out.read_text())["results"][args.case]
    print(f"[budget_sweep] {budget} seed {seed}: ATE RMSE {row.get('ate', {}).get('rmse_cm', float('nan')):.2f} cm",
          file=sys.stderr, flush=True)
    return row


def summary(rows: dict) -> dict:
    """Per budget: the seeds' ATE RMSE, mean, sd, and the worst median / max frame error."""
    out = {}
    for budget, by_seed in rows.items():
        ok = {s: r for s, r in by_seed.items() if "ate" in r}
        rmse = [r["ate"]["rmse_cm"] for r in ok.values()]
        out[budget] = {
            "overrides": BUDGETS[budget], "rmse_cm": {s: r["ate"]["rmse_cm"] for s, r in sorted(ok.items())},
            "mean_rmse_cm": statistics.fmean(rmse) if rmse else None,
            "sd_rmse_cm": statistics.stdev(rmse) if len(rmse) > 1 else None,
            "median_cm": max((r["ate"]["median_cm"] for r in ok.values()), default=None),
            "max_cm": max((r["ate"]["max_cm"] for r in ok.values()), default=None),
            "wall_s_per_frame": statistics.fmean(r["wall_s_per_frame"] for r in ok.values()) if ok else None,
            "tracking_failures": sum(r.get("tracking_failures", 0) for r in ok.values()),
            "errors": {s: r["error"] for s, r in by_seed.items() if "error" in r},
        }
    return out


def table(summ: dict) -> str:
    f = lambda v: "-" if v is None else f"{v:.2f}"
    lines = ["| budget | ATE RMSE per seed [cm] | mean (sd) | worst median | worst max | wall s/frame |",
             "| --- | --- | --- | ---: | ---: | ---: |"]
    for b, s in summ.items():
        per = " / ".join(f(v) for v in s["rmse_cm"].values()) or "-"
        lines.append(f"| {b} | {per} | {f(s['mean_rmse_cm'])} ({f(s['sd_rmse_cm'])}) | {f(s['median_cm'])} | "
                     f"{f(s['max_cm'])} | {f(s['wall_s_per_frame'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    from benchmarks.harness import machine
    jobs = [(b, s) for b in args.budgets for s in args.seeds]
    record = {"case": args.case, "overrides": args.set, "jobs": args.jobs, "machine": machine(torch.device(args.device))}
    rows: dict = {b: {} for b in args.budgets}
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(max(1, args.jobs)) as pool:
        futures = {pool.submit(run_one, b, s, args, pathlib.Path(tmp)): (b, s) for b, s in jobs}
        for fut in as_completed(futures):            # the JSON after every run: a killed sweep keeps its runs
            b, s = futures[fut]
            rows[b][s] = fut.result()
            summ = summary(rows)
            write_json(args.out, {**record, "summary": summ, "runs": rows})
    print(table(summ))
    return 0


if __name__ == "__main__":
    sys.exit(main())
