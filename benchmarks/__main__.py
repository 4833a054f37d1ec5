"""``python -m benchmarks [--device cpu|cuda] [--quick] [--ops triplane,...] [--out results.json]``

Times every op against the pure-torch baselines, prints a markdown table and writes the
rows with the machine record as JSON (default ``benchmarks/results/<device>[-quick].json``).
Exit code: 0, or 1 if an implementation raised (rows with status "error").
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

import torch

from plgslam.host_memory import reuse_freed_memory
from plgslam.host_threads import describe as describe_host_threads

from . import harness as H

OPS = ("triplane", "raysample", "composite", "render_loss", "smoothness")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--quick", action="store_true", help="fewer sizes and repetitions, no torch-compile rows")
    p.add_argument("--ops", default=",".join(OPS), help=f"comma-separated subset of {','.join(OPS)}")
    p.add_argument("--impls", default=",".join(H.IMPLS), help=f"comma-separated subset of {','.join(H.IMPLS)}")
    p.add_argument("--cases", default="", help="comma-separated substrings: keep only the matching case names")
    p.add_argument("--out", help="results JSON path ('-' for none); default benchmarks/results/<device>[-quick].json")
    p.add_argument("--budget", type=float, help="seconds of timed repetitions per implementation and case")
    p.add_argument("--direct", action="store_true",
                   help="call the backend bindings directly, without plgslam.ops' input checks (GPU syncs)")
    p.add_argument("--wait-quiet", type=float, default=0, metavar="S",
                   help="wait up to S seconds for an idle CPU before each measurement (shared machines)")
    p.add_argument("--retries", type=int, default=None, metavar="N",
                   help="re-measure up to N times while other processes used > 10%% of the cores "
                        "(default 2 on CPU, 0 on CUDA)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--table", metavar="JSON", nargs="+",
                   help="only print the tables of earlier results files (rows of several files are joined)")
    p.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # tests: tiny sizes
    return p


def settings(args) -> H.Settings:
    dev = torch.device(args.device)
    s = H.Settings(device=dev, quick=args.quick or args.tiny, tiny=args.tiny,
                   impls=tuple(i for i in args.impls.split(",") if i), direct=args.direct,
                   cases=tuple(c for c in args.cases.split(",") if c))
    if s.quick:
        s.budget_s, s.min_reps, s.max_reps, s.warmup, s.n_sets, s.compile = 0.2, 3, 50, 1, 2, False
    elif s.cuda:
        s.budget_s, s.min_reps, s.max_reps, s.warmup = 1.0, 20, 2000, 5
    else:
        s.budget_s, s.min_reps, s.max_reps, s.warmup = 1.5, 5, 200, 1
    s.retries = (0 if s.cuda or s.tiny else 2) if args.retries is None else args.retries
    s.quiet_wait = args.wait_quiet
    if args.budget is not None:
        s.budget_s = args.budget
    return s


def _load(m: dict) -> str:
    la = lambda v: "?" if v is None else "/".join(f"{x:.2f}" for x in v)  # noqa: E731
    busy = lambda v: "?" if v is None else f"{100 * v:.0f}%"  # noqa: E731
    return (f"{la(m.get('loadavg_start'))} -> {la(m.get('loadavg_end'))} (cores busy before/after: "
            f"{busy(m.get('cpu_busy_start'))}/{busy(m.get('cpu_busy_end'))})")


def print_tables(res: dict):
    m = res["machine"]
    print(f"{m['card'] or m['cpu']}, {m['torch_threads']} torch threads, load {_load(m)}; torch {m['torch']}, warp {m['warp']}, taichi {m['taichi']}, "
          f"python {m['python']}, {m['date']}, commit {m['git_commit']}; "
          f"{'bindings called directly (--direct)' if res['settings'].get('direct') else 'through plgslam.ops'}\n")
    print(H.table(res["rows"]))
    if res.get("targets"):
        print("\nTargets (speedup vs torch-eslam; reported, not asserted):\n")
        print(H.targets_table(res["targets"]))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.table:
        res = None
        for path in args.table:
            with open(path) as f:
                r = json.load(f)
            if res is None:
                res = r
            else:
                res["rows"] += r["rows"]
                res["targets"] = res.get("targets", []) + r.get("targets", [])
        print_tables(res)
        return 0
    ops = [o for o in args.ops.split(",") if o]
    bad = [o for o in ops if o not in OPS]
    if bad:
        print(f"benchmarks: unknown op(s) {bad}; choose from {OPS}", file=sys.stderr)
        return 2
    if args.device == "cuda" and not torch.cuda.is_available():
        print("benchmarks: --device cuda but torch sees no CUDA device", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    s = settings(args)
    host_memory = reuse_freed_memory()   # as inside plgslam.SLAM: large CPU tensors reuse freed memory
    if args.wait_quiet:  # then again before each measurement
        H.wait_quiet(args.wait_quiet)
    info = H.machine(s.device)
    info["host_memory"] = host_memory
    info["host_threads"] = describe_host_threads()
    s.bandwidth = H.measure_bandwidth(s.device, 16 if s.tiny else 256)
    info["measured_bandwidth_gbs"] = s.bandwidth / 1e9
    if info.get("nominal_bandwidth_gbs"):
        s.bandwidth = info["nominal_bandwidth_gbs"] * 1e9
    info["floor_bandwidth_gbs"] = s.bandwidth / 1e9
    print(f"benchmarks on {info['card'] or info['cpu']} ({info['torch_threads']} torch threads, "
          f"load {info['loadavg_start']}), torch {info['torch']}, warp {info['warp']}, taichi {info['taichi']}",
          file=sys.stderr, flush=True)
    out = args.out or os.path.join(H.ROOT, "benchmarks", "results",
                                   f"{args.device}{'-tiny' if s.tiny else '-quick' if s.quick else ''}.json")
    rows = []
    for i, op in enumerate(ops):
        rows += importlib.import_module(f"benchmarks.bench_{op}").run(s)
        result = _result(info, s, ops, rows, complete=i == len(ops) - 1)
        if out != "-":  # after every op, so a cut-off run leaves its rows
            os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
            with open(out, "w") as f:
                json.dump(result, f, indent=1, default=str)
    print_tables(result)
    if out != "-":
        print(f"wrote {out}", file=sys.stderr)
    return 1 if any(r["status"] == "error" for r in rows) else 0


def _result(info: dict, s: H.Settings, ops: list, rows: list, complete: bool) -> dict:
    info = dict(info, loadavg_end=list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                cpu_busy_end=H.cpu_busy(0.2))
    return {"schema": H.SCHEMA, "machine": info,
              "settings": {"device": str(s.device), "quick": s.quick, "tiny": s.tiny, "budget_s": s.budget_s,
                           "min_reps": s.min_reps, "max_reps": s.max_reps, "warmup": s.warmup,
                           "n_sets": s.n_sets, "compile": s.compile, "direct": s.direct,
                           "retries": s.retries, "quiet_wait": s.quiet_wait, "busy_max": s.busy_max, "ops": ops, "impls": list(s.impls), "cases": list(s.cases)},
              "complete": complete, "rows": rows, "targets": H.targets(rows, s.device.type)}


if __name__ == "__main__":
    sys.exit(main())
