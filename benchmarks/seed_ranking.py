"""Issue #8's ranking over SLAM seeds: the full system against one map, from finished long_sequence results.

A single 1500-frame run of either system scatters by more than the two differ (benchmarks/README.md,
sessions 28-34), so one seed ranks nothing. This gathers the finished rows of every given results
JSON, pairs the full system (rows ``full`` or ``spill``: the same defaults) with one map
(``no_submaps``) by machine, frames, size, layout and SLAM seed, and reports per seed and over the
seeds (mean, and how many seeds each wins) the ATE RMSE and the completion ratio.

    python -m benchmarks.seed_ranking benchmarks/results/long-sequence-cpu-eight-rooms-1500-80x60-seed*-*.json \\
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


def _seed(record: dict, row: dict) -> int:
    """The row's SLAM seed: the record's, else its ``seed=N`` override, else the default 0."""
    if record.get("slam_seed") is not None:
        return int(record["slam_seed"])
    found = [o.split("=", 1)[1] for o in row.get("overrides", []) if o.startswith("seed=")]
    return int(found[-1]) if found else 0


def _value(row: dict, path: tuple) -> float | None:
    for key in path:
        row = row.get(key) if isinstance(row, dict) else None
    return None if row is None else float(row)


def gather(records: list[dict], pool_gpus: bool = False) -> dict:
    """(machine, frames, size, layout) -> seed -> {"full": row, "one": row}, finished rows only. The
    machine is the card's name, or with ``pool_gpus`` "cuda" for every card (a seed then keeps its last pair)."""
    groups: dict = {}
    for rec in records:
        m = rec.get("machine", {})
        card = "cuda" if pool_gpus and m.get("card") else m.get("card")
        where = (card or m.get("device", "?"), rec.get("frames"), rec.get("size"), rec.get("layout"))
        for name, row in rec.get("results", {}).items():
            side = "full" if name in FULL else "one" if name == ONE else None
            if side is None or row.get("incomplete") or "error" in row or _value(row, MEASURES["ate_rmse_cm"][0]) is None:
                continue
            groups.setdefault(where, {}).setdefault(_seed(rec, row), {})[side] = row
    return groups


def rank(pairs: dict) -> dict:
    """Per seed (both systems finished) each measure for both and its winner; over the seeds the mean and the wins."""
    seeds = sorted(s for s, p in pairs.items() if {"full", "one"} <= p.keys())
    per_seed, summary = {}, {}
    for key, (path, better) in MEASURES.items():
        vals = {s: (_value(pairs[s]["full"], path), _value(pairs[s]["one"], path)) for s in seeds}
        vals = {s: v for s, v in vals.items() if None not in v}
        for s, (f, o) in vals.items():
            per_seed.setdefault(s, {})[key] = {"full": f, "one_map": o,
                                               "winner": "tie" if f == o else "full" if better(f, o) == f else "one_map"}
        if vals:
            full, one = [v[0] for v in vals.values()], [v[1] for v in vals.values()]
            summary[key] = {"seeds": len(vals), "full_mean": statistics.fmean(full), "one_map_mean": statistics.fmean(one),
                            "full_wins": sum(per_seed[s][key]["winner"] == "full" for s in vals),
                            "one_map_wins": sum(per_seed[s][key]["winner"] == "one_map" for s in vals)}
    return {"per_seed": per_seed, "summary": summary}


def table(where: tuple, ranked: dict) -> str:
    lines = [f"## {where[0]}, {where[1]} frames, {where[2]}, {where[3]}", "",
             "| SLAM seed | ATE RMSE full / one map [cm] | comp. ratio full / one map [%] |", "| --- | --- | --- |"]
    cell = lambda r, k, fmt: "-" if k not in r else f"{r[k]['full']:{fmt}} / {r[k]['one_map']:{fmt}} ({r[k]['winner']})"
    for s, r in sorted(ranked["per_seed"].items()):
        lines.append(f"| {s} | {cell(r, 'ate_rmse_cm', '.2f')} | {cell(r, 'comp_ratio_pct', '.2f')} |")
    for k, v in ranked["summary"].items():
        lines.append(f"\n{k}: mean {v['full_mean']:.3f} (full) against {v['one_map_mean']:.3f} (one map) over "
                     f"{v['seeds']} seeds; full wins {v['full_wins']}, one map {v['one_map_wins']}")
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
        if ranked["per_seed"]:
            print(table(where, ranked) + "\n")
            out.append({"machine": where[0], "frames": where[1], "size": where[2], "layout": where[3], **ranked})
    if not out:
        print("no seed has a finished full-system row and a finished one-map row", file=sys.stderr)
        return 1
    if a.out:
        a.out.write_text(json.dumps({"sources": [str(p) for p in a.results], "groups": out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
