"""Helpers of the whole-system benchmarks (benchmarks/long_sequence.py, benchmarks/quality.py):
memory segments, peak meters, targets and the paper's table. The runs themselves are checked by
hand (they take minutes)."""
import pathlib
import subprocess
import statistics
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.long_sequence import build_parser, segment_ends, table  # noqa: E402
from benchmarks.quality import check_targets, teddy_folder  # noqa: E402
from benchmarks.slam_runs import paper_table  # noqa: E402
from _common import FAST_SLAM  # noqa: E402


def test_segment_ends_at_quarter_half_and_end():
    assert segment_ends(1500) == {375: 0.25, 750: 0.5, 1500: 1.0}
    assert segment_ends(10) == {3: 0.25, 5: 0.5, 10: 1.0}
    assert segment_ends(1) == {1: 1.0}                          # coinciding ends keep the larger fraction


_PEAK_SCRIPT = """
import torch
from benchmarks.slam_runs import MemoryMeter
meter = MemoryMeter(torch.device("cpu"))
meter.reset()
block = bytearray(200 * 2**20)
block[::4096] = b"x" * len(block[::4096])                  # touch every page
high = meter.peaks()["rss_peak_mb"]
del block
meter.reset()
low = meter.peaks()
print(high, low["rss_peak_mb"], "gpu_peak_mb" in low)
"""


@pytest.mark.skipif(not pathlib.Path("/proc/self/clear_refs").exists(), reason="Linux /proc only")
def test_memory_meter_peak_rss_resets():
    # A fresh interpreter: inside the suite, libraries loaded by earlier tests may keep freed
    # pages resident, and the process peak is already above the block (measured: 1090 MB).
    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    high, low, has_gpu = float(out[0]), float(out[1]), out[2] == "True"
    assert not has_gpu
    assert high - low > 150, (high, low)        # the 200 MiB peak was forgotten


def test_targets_and_tables():
    good = {"ate": {"rmse_cm": 0.9, "mean_cm": 0.8}, "mesh": {"accuracy_cm": 1.5, "completion_cm": 2.0,
                                                          "completion_ratio_pct": 93.0},
            "mesh_observed": {"accuracy_cm": 1.5, "completion_cm": 1.0, "completion_ratio_pct": 97.0}}
    assert all(check_targets("synthetic_room", good).values())
    bad = {**good, "mesh": {**good["mesh"], "completion_ratio_pct": 80.0}}
    assert check_targets("synthetic_room", bad) == {"ate.rmse_cm <= 1.0": True, "mesh.accuracy_cm <= 2.0": True,
                                                    "mesh.completion_ratio_pct >= 90.0": False,
                                                    "mesh_observed.completion_ratio_pct >= 90.0": True}
    assert check_targets("synthetic_room", {"ate": good["ate"]})["mesh.accuracy_cm <= 2.0"] is None
    assert check_targets("teddy_320", good) == {}
    t = paper_table({"full": good, "broken": {"error": "boom"}}).splitlines()
    assert t[0].split("|")[2:7] == [" Acc. [cm] ", " Comp. [cm] ", " Comp. ratio [%] ", " ATE mean [cm] ",
                                    " ATE RMSE [cm] "]
    assert "| full | 1.50 | 2.00 | 93.00 | 0.80 | 0.90 |" in t[2] and "boom" in t[3]
    row = {**good, "seconds_per_frame": {"track": 0.1, "map": 0.2},
           "memory": [{"fraction": 0.25, "gpu_peak_mb": 100.0, "rss_peak_mb": 900.0, "gpu_mb": 40.0},
                      {"fraction": 0.5, "gpu_peak_mb": 120.0, "rss_peak_mb": 950.0, "gpu_mb": 41.0},
                      {"fraction": 1.0, "gpu_peak_mb": 150.0, "rss_peak_mb": 990.0, "gpu_mb": 42.0},
                      {"fraction": "mesh", "gpu_peak_mb": 999.0, "rss_peak_mb": 999.0}]}
    line = table({"full": row, "no_submaps": {"incomplete": True, "frames_done": 400, "frames_total": 1500}})
    assert "| 0.300 | 100 | 120 | 150 | 900 | 950 | 990 | 40 | 41 | 42 |" in line and "incomplete: 400 of 1500" in line


def test_long_sequence_defaults_are_issue_8s():
    a = build_parser().parse_args([])
    assert a.frames >= 1500 and a.only == ["full", "no_submaps", "no_global_ba", "no_joint_encoding"]


def test_teddy_folder(tmp_path):
    assert teddy_folder(str(tmp_path)) == tmp_path
    with pytest.raises(FileNotFoundError, match="--teddy"):
        teddy_folder(str(tmp_path / "missing"))


def test_long_sequence_resume_after_the_last_frame_only_evaluates(tmp_path, monkeypatch):
    """A run stopped during the evaluation (after its last frame) resumes from a checkpoint of
    every frame: the resume evaluates and tracks no frame again."""
    import benchmarks.long_sequence as L
    from _common import FAST_SLAM
    from plgslam.slam import SLAM

    argv = ["--device", "cpu", "--frames", "6", "--size", "40x30", "--runs", str(tmp_path), "--resume",
            "--set", *[o for o in FAST_SLAM if not o.startswith("device=")]]
    args = L.build_parser().parse_args(argv)
    calls = {"evaluate": 0, "tracked": 0}

    def killed(*a, **k):
        calls["evaluate"] += 1
        raise KeyboardInterrupt("killed during the evaluation")
    monkeypatch.setattr(L, "evaluate_run", killed)
    with pytest.raises(KeyboardInterrupt):
        L.run_setting("full", args)
    assert (tmp_path / "full" / "checkpoint.pt").is_file()
    assert len(SLAM.load(tmp_path / "full" / "checkpoint.pt").refs) == 6

    track = SLAM.track
    monkeypatch.setattr(SLAM, "track", lambda self, *a, **k: calls.__setitem__("tracked", calls["tracked"] + 1)
                        or track(self, *a, **k))
    monkeypatch.setattr(L, "evaluate_run", lambda result, dataset, slam: {"ate_rmse_cm": 0.0, "frames": len(slam.refs)})
    row = L.run_setting("full", args)
    assert calls == {"evaluate": 1, "tracked": 0} and row["frames"] == 6 and row["resumed_at"] == [6]
    assert not (tmp_path / "full" / "checkpoint.pt").exists()
    assert len(SLAM.load(tmp_path / "full" / "final.pt").refs) == 6


@pytest.mark.slow
def test_long_sequence_segments_carry_the_spill_counts_so_far(tmp_path, monkeypatch):
    """With spill (the default), each memory segment holds the spill files written and read so far,
    so a run whose evaluation never finishes still reports the spill's cost; without, no such entry."""
    import benchmarks.long_sequence as L
    from _common import FAST_SLAM

    monkeypatch.setattr(L, "evaluate_run", lambda result, dataset, slam: {"frames": len(slam.refs)})
    argv = ["--device", "cpu", "--frames", "4", "--size", "40x30", "--runs", str(tmp_path),
            "--set", *[o for o in FAST_SLAM if not o.startswith("device=")],
            "submaps.size=0.04", "submaps.hysteresis=0.01", "submaps.margin=2.0"]      # small boxes: switches
    for name in ("full", "no_spill"):
        row = L.run_setting(name, L.build_parser().parse_args(argv))
        frames = [s for s in row["memory"] if s["fraction"] != "mesh"]
        assert [s["frames"] for s in frames] == [1, 2, 4]
        if name == "no_spill":
            assert not any("spill" in s for s in frames) and "spill" not in row
            continue
        writes = [s["spill"]["writes"] for s in frames]
        # the row's count also holds the writes after the last frame's segment (final BA rounds)
        assert writes == sorted(writes) and 0 < writes[-1] <= row["spill"]["writes"]
        assert all(s["spill"]["write_s"] >= 0 and s["spill"]["reads"] >= 0 for s in frames)


def test_long_sequence_resume_keeps_a_row_finished_after_its_parent_stopped(tmp_path, monkeypatch):
    """A worker that wrote its row after the parent was killed is not run again on --resume."""
    import json

    import benchmarks.long_sequence as L
    for name, row in {"no_submaps": {"ate": {"rmse_cm": 0.8}}, "full": {"incomplete": True}}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "row.json").write_text(json.dumps(row))
    started = []

    class Finished:                        # a worker that finishes at once
        def __init__(self, name):
            started.append(name)
            (tmp_path / name / "row.json").write_text(json.dumps({"ate": {"rmse_cm": 1.2}}))

        def wait(self):
            return 0
    monkeypatch.setattr(L, "_start_worker", lambda name, *a: Finished(name))
    out = tmp_path / "results.json"
    L.main(["--device", "cpu", "--runs", str(tmp_path), "--out", str(out), "--resume", "--only", "full", "no_submaps",
            "--set", "seed=3"])
    record = json.loads(out.read_text())
    results = record["results"]
    assert started == ["full"] and (record["seed"], record["slam_seed"]) == (0, 3)     # the scene's, the SLAM's
    assert results["no_submaps"]["ate"]["rmse_cm"] == 0.8 and results["full"]["ate"]["rmse_cm"] == 1.2


def test_seed_ranking_pairs_the_systems_by_machine_and_seeds_and_counts_the_wins(tmp_path):
    from benchmarks.seed_ranking import gather, main, rank
    row = lambda ate, ratio, *over: {"ate": {"rmse_cm": ate}, "mesh": {"completion_ratio_pct": ratio},
                                     "overrides": list(over)}
    cpu = {"machine": {"device": "cpu"}, "frames": 1500, "size": "80x60", "layout": "eight_rooms"}
    records = [
        {**cpu, "slam_seed": 0, "results": {"full": row(1.3, 50.7)}},
        {**cpu, "slam_seed": 0, "results": {"no_submaps": row(1.1, 51.0)}},
        {**cpu, "results": {"spill": row(1.0, 51.0, "seed=1"), "no_submaps": row(1.4, 50.8, "seed=1"),
                            "no_global_ba": row(0.1, 99.0, "seed=1")}},          # an ablation row: not ranked
        {**cpu, "slam_seed": 2, "results": {"full": {**row(0.5, 60.0), "incomplete": True}, "no_submaps": row(1.1, 51.0)}},
        {**cpu, "seed": 3, "slam_seed": 0, "results": {"full": row(0.8, 52.0), "no_submaps": row(1.5, 49.0)}},  # scene 3
        {**cpu, "machine": {"card": "H100"}, "slam_seed": 0, "results": {"full": row(2.0, 50.2), "no_submaps": row(0.9, 50.6)}},
    ]
    groups = gather(records)
    assert set(groups) == {("cpu", 1500, "80x60", "eight_rooms"), ("H100", 1500, "80x60", "eight_rooms")}
    ranked = rank(groups[("cpu", 1500, "80x60", "eight_rooms")])
    runs = {(r["scene"], r["slam_seed"]): r for r in ranked["per_run"]}
    assert sorted(runs) == [(0, 0), (0, 1), (3, 0)]                 # seed 2's full row is unfinished
    assert runs[(0, 0)]["ate_rmse_cm"]["winner"] == "one_map"
    assert runs[(0, 1)]["comp_ratio_pct"]["winner"] == "full"
    assert runs[(3, 0)]["ate_rmse_cm"]["full"] == 0.8              # scene 3 is paired apart from scene 0
    ate, ratio = ranked["summary"]["ate_rmse_cm"], ranked["summary"]["comp_ratio_pct"]
    assert (ate["full_wins"], ate["one_map_wins"]) == (2, 1)
    assert ate["full_mean"] == pytest.approx(3.1 / 3) and ate["one_map_mean"] == pytest.approx(4.0 / 3)
    diffs = [0.2, -0.4, -0.7]                                        # full - one map per pair
    assert ate["mean_difference"] == pytest.approx(-0.3)
    assert ate["difference_stderr"] == pytest.approx(statistics.stdev(diffs) / 3 ** 0.5)
    assert ratio["mean_difference"] == pytest.approx((-0.3 + 0.2 + 3.0) / 3)
    assert (ranked["summary"]["full_wins_both"], ranked["summary"]["one_map_wins_both"]) == (2, 1)
    assert rank(groups[("H100", 1500, "80x60", "eight_rooms")])["summary"]["ate_rmse_cm"]["difference_stderr"] is None
    h200 = {**cpu, "machine": {"card": "H200"}, "slam_seed": 1, "results": {"full": row(1.0, 50.5), "no_submaps": row(1.1, 50.4)}}
    pooled = gather([*records, h200], pool_gpus=True)
    pooled_runs = rank(pooled[("cuda", 1500, "80x60", "eight_rooms")])["per_run"]
    assert [(r["scene"], r["slam_seed"]) for r in pooled_runs] == [(0, 0), (0, 1)]   # H100 and H200 seeds
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(SystemExit):
        main([str(bad)])


def test_real_data_runs_a_sequence_named_by_data(tmp_path):
    """`--sequences NAME --data NAME=demo`: the synthetic scene at --size, scored like a real one;
    a name with no folder is reported, not a traceback."""
    from benchmarks import real_data
    out = tmp_path / "r.json"
    assert real_data.main(["--sequences", "synth", "--data", "synth=demo", "--device", "cpu", "--size", "32x24",
                           "--frames", "3", "--peers", "--set", *[o for o in FAST_SLAM if not o.startswith("device=")],
                           "--out", str(out)]) == 0
    import json
    res = json.loads(out.read_text())["results"]["synth"]
    row = res["plgslam"]["rows"][0]
    assert row["frames"] == 3 and row["ate_rmse_cm"] >= 0 and row["fps"] > 0
    assert res["folder"] == "demo"
    assert real_data.main(["--sequences", "nowhere", "--device", "cpu", "--peers", "--out", str(out)]) == 0
    assert "nowhere" not in json.loads(out.read_text())["results"]
