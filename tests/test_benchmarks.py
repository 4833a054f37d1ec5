"""Smoke test of the kernel microbenchmarks: tiny sizes on CPU, JSON schema only (no timing asserts)."""
import json
import pathlib
import sys

import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import __main__ as bench_main  # noqa: E402
from benchmarks import harness as H  # noqa: E402

ROW_KEYS = {"op", "case", "impl", "status", "reason", "params", "first_call_ms", "median_ms", "p25_ms",
            "p75_ms", "iqr_ms", "reps", "speedup", "max_rel_err", "min_bytes", "flops", "floor_ms",
            "floor_fraction", "others_busy", "tries"}
MACHINE_KEYS = {"device", "cpu", "card", "torch_threads", "loadavg_start", "loadavg_end", "cpu_busy_start", "python", "torch",
                "warp", "taichi", "date", "git_commit", "measured_bandwidth_gbs"}


def test_tiny_run_writes_schema(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = bench_main.main(["--device", "cpu", "--tiny", "--budget", "0.01", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["schema"] == H.SCHEMA
    assert MACHINE_KEYS <= set(res["machine"])
    assert res["machine"]["git_commit"]
    assert {r["op"] for r in res["rows"]} == set(bench_main.OPS)
    for r in res["rows"]:
        assert r["status"] in ("ok", "n/a"), r
        if r["status"] != "ok":
            assert r["reason"]
            continue
        assert ROW_KEYS <= set(r), set(r) ^ ROW_KEYS
        assert r["reps"] >= 3 and r["p25_ms"] <= r["median_ms"] <= r["p75_ms"]
        assert r["first_call_ms"] > 0
        if r["impl"] == H.BASELINE:
            assert abs(r["speedup"] - 1) < 1e-9
    names = {(r["op"], r["impl"]) for r in res["rows"]}
    assert ("triplane", "torch-compile") in names  # reported, as skipped in quick mode
    assert "| op | case | impl |" in capsys.readouterr().out


def test_options_and_errors(tmp_path):
    assert bench_main.main(["--ops", "nope", "--out", "-"]) == 2
    rc = bench_main.main(["--tiny", "--ops", "composite", "--impls", "torch-eslam,torch-ref",
                          "--budget", "0", "--out", str(tmp_path / "c.json")])
    rows = json.loads((tmp_path / "c.json").read_text())["rows"]
    assert rc == 0 and {r["impl"] for r in rows} == {"torch-eslam", "torch-ref"}
    assert all(r["max_rel_err"] < 1e-4 for r in rows if r["impl"] == "torch-eslam")


def test_failing_impl_is_reported():
    s = H.Settings(device=torch.device("cpu"), budget_s=0, min_reps=2, warmup=0, n_sets=1)

    def boom(x):
        raise RuntimeError("kernel exploded")

    ok = lambda x: (x["a"] * 2,)  # noqa: E731
    rows = H.run_case("demo", "c", {}, {H.BASELINE: ok, H.REFERENCE: ok, "warp": boom, "taichi": "not here"},
                      [{"a": torch.ones(3)}], s)
    by = {r["impl"]: r for r in rows}
    assert by["warp"]["status"] == "error" and "exploded" in by["warp"]["reason"]
    assert by["taichi"]["status"] == "n/a"
    assert by[H.BASELINE]["speedup"] == 1.0 and "error" in H.table(rows)


def test_input_builders():
    g = torch.Generator().manual_seed(0)
    p = H.ray_points(50, 7, g)
    assert p.shape == (350, 3) and bool(((p > 0) & (p < 1)).all())
    layout = H.tiny_layout()
    f = layout.init_features(generator=g)
    assert torch.equal(H.pack_nchw(H.planes_nchw(f, layout)), f)
