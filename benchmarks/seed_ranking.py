"""Issue #8's ranking over seeds: the full system against one map, from finished long_sequence results.

A single 1500-frame run of either system scatters by more than the two differ,
so one run ranks nothing. This gathers the finished rows of every given results
JSON, pairs the full system (rows ``full`` or ``spill``: the same defaults) with one map
(``no_submaps``) by machine, frames, size and layout, and within those by the scene's seed and the
SLAM seed, and reports per pair and over the pairs (means, how many pairs each wins, and the mean
paired difference full - one map with its standard error) the ATE RMSE and the completion ratio.

    python -m benchmarks.seed_ranking benchmarks/results/long-sequence-cpu-eight-rooms-1500-80x60-seed*-*.json \\
        benchmarks/results/long-sequence-h200-eight-rooms-1500-scene*-full-and-one-map.json \\
        --out benchmarks/results/seed-ranking-eight-rooms-1500.json     # --pool-gpus: every card as one GPU
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

FULL, ONE = ("full", "spill"), "no_submaps"
MEASURES = {"ate_rmse_cm": (("ate", "rmse_cm"), min), "comp_ratio_pct": (("mesh", "completion_ratio_pct"), max)}


def _seeds(record: dict, row: dict) -> tuple[int, int]:
    """The row's (scene seed, SLAM seed). The scene's is the record's ``seed`` (default 0); the SLAM seed
    is the record's, else the row's ``seed=N`` override, else the default 0."""
    scene = int(record.get("seed") or 0)
    if record.get("slam_seed") is not None:
        return scene, int(record["slam_seed"])
    found = [o.split("=", 1)[1] for o in row.get("overrides", []) if o.startswith("seed=")]
    return scene, int(found[-1]) if found else 0


def _value(row: dict, path: tuple) -> float | None:
    for key in path:
        row = row.get(key) if isinstance(row, dict) else None
    return None if row is None else float(row)


def gather(records: list[dict], pool_gpus: bool = False) -> dict:
    """(machine, frames, size, layout) -> (scene seed, SLAM seed) -> {"full": row, "one": row}, finished rows
    only. The machine is the card's name, or with ``pool_gpus`` "cuda" for every card (a pair of seeds then
    keeps its last rows)."""
    groups: dict = {}
    for rec in records:
        m = rec.get("machine", {})
        card = "cuda" if pool_gpus and m.get("card") else m.get("card")
        where = (card or m.get("device", "?"), rec.get("frames"), rec.get("size"), rec.get("layout"))
        for name, row in rec.get("results", {}).items():
            side = "full" if name in FULL else "one" if name == ONE else None
            if side is None or row.get("incomplete") or "error" in row or _value(row, MEASURES["ate_rmse_cm"][0]) is None:
                continue
            groups.setdefault(where, {}).setdefault(_seeds(rec, row), {})[side] = row
    return groups


def rank(pairs: dict) -> dict:
    """Per pair of seeds (both systems finished) each measure for both and its winner; over the pairs the
    means, the wins, and the mean of the paired differences full - one map with its standard error."""
    keys = sorted(k for k, p in pairs.items() if {"full", "one"} <= p.keys())
    per_run = {k: {"scene": k[0], "slam_seed": k[1]} for k in keys}
    summary = {}
    for name, (path, better) in MEASURES.items():
        vals = {k: (_value(pairs[k]["full"], path), _value(pairs[k]["one"], path)) for k in keys}
        vals = {k: v for k, v in vals.items() if None not in v}
        for k, (f, o) in vals.items():
            per_run[k][name] = {"full": f, "one_map": o,
                                "winner": "tie" if f == o else "full" if better(f, o) == f else "one_map"}
        if vals:
            full, one = [v[0] for v in vals.values()], [v[1] for v in vals.values()]
            diff = [f - o for f, o in vals.values()]
            summary[name] = {"pairs": len(vals), "full_mean": statistics.fmean(full),
                             "one_map_mean": statistics.fmean(one), "mean_difference": statistics.fmean(diff),
                             "difference_stderr": statistics.stdev(diff) / len(diff) ** 0.5 if len(diff) > 1 else None,
                             "full_wins": sum(per_run[k][name]["winner"] == "full" for k in vals),
                             "one_map_wins": sum(per_run[k][name]["winner"] == "one_map" for k in vals)}
    both = [r for r in per_run.values() if all(m in r for m in MEASURES)]
    for side in ("full", "one_map"):
        summary[f"{side}_wins_both"] = sum(all(r[m]["winner"] == side for m in MEASURES) for r in both)
    return {"per_run": [r for r in per_run.values() if any(m in r for m in MEASURES)], "summary": summary}


def table(where: tuple, ranked: dict) -> str:
    lines = [f"## {where[0]}, {where[1]} frames, {where[2]}, {where[3]}", "",
             "| scene seed | SLAM seed | ATE RMSE full / one map [cm] | comp. ratio full / one map [%] |",
             "| --- | --- | --- | --- |"]
    cell = lambda r, k, fmt: "-" if k not in r else f"{r[k]['full']:{fmt}} / {r[k]['one_map']:{fmt}} ({r[k]['winner']})"
    for r in ranked["per_run"]:
        lines.append(f"| {r['scene']} | {r['slam_seed']} | {cell(r, 'ate_rmse_cm', '.2f')} | {cell(r, 'comp_ratio_pct', '.2f')} |")
    summary = ranked["summary"]
    for k in MEASURES:
        if k in summary:
            v = summary[k]
            se = "" if v["difference_stderr"] is None else f" +- {v['difference_stderr']:.3f} (standard error)"
            lines.append(f"\n{k}: mean {v['full_mean']:.3f} (full) against {v['one_map_mean']:.3f} (one map) over "
                         f"{v['pairs']} pairs; full - one map {v['mean_difference']:+.3f}{se}; "
                         f"full wins {v['full_wins']}, one map {v['one_map_wins']}")
    lines.append(f"\nboth measures: full wins {summary['full_wins_both']}, one map {summary['one_map_wins_both']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", type=Path, help="long_sequence results JSON files")
    p.add_argument("--out", type=Path, help="write the ranking here as JSON")
    p.add_argument("--pool-gpus", action="store_true", help="rank the runs of every GPU card together")
    a = p.parse_args(argv)
    records = []
    for path in a.results:
        try:
            records.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            p.error(f"{path}: not a readable long_sequence results JSON ({e})")
    out = []
    for where, pairs in sorted(gather(records, a.pool_gpus).items(), key=str):
        ranked = rank(pairs)
        if ranked["per_run"]:
            print(table(where, ranked) + "\n")
            out.append({"machine": where[0], "frames": where[1], "size": where[2], "layout": where[3], **ranked})
    if not out:
        print("no pair of seeds has a finished full-system row and a finished one-map row", file=sys.stderr)
        return 1
    if a.out:
        a.out.write_text(json.dumps({"sources": [str(p) for p in a.results], "groups": out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
