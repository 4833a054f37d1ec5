"""The runner and the ``plgslam`` command: run (demo and a dataset object), eval, errors."""
import json

import numpy as np
import pytest
import yaml

from plgslam import eval as ev
from plgslam.cli import build_parser, main
from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.runner import run_to_folder

FAST = ["device=cpu", "backend=torch", "tracking.pixels=200", "tracking.iters=5", "mapping.pixels=400",
        "mapping.iters=5", "mapping.first_iters=20", "global_ba.iters=3", "submaps.init_iters=10",
        "field.channels=8", "field.geo_voxels=[0.24,0.12]", "field.app_voxels=[0.24,0.12]",
        "render.n_stratified=16", "mesh.voxel=0.1"]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "demo"
    rc = main(["run", "demo", "--out", str(out), "--demo-frames", "6", "--quiet", "--set", *FAST])
    return rc, out


def test_run_demo_writes_the_run_folder(demo_run):
    rc, out = demo_run
    assert rc == 0
    for name in ("trajectory.txt", "metrics.json", "config.yaml", "log.txt", "trajectory.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    ts, poses = ev.load_trajectory_tum(out / "trajectory.txt")
    assert poses.shape == (6, 4, 4) and np.isfinite(poses).all() and len(ts) == 6
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 6 and m["tracking_failures"] == 0
    assert 0 <= m["ate"]["rmse_cm"] < 10.0          # demo has GT; measured 3.3 cm for these 6 frames
    assert m["keyframes"] == 2 and m["keyframe_bytes"] == 2 * (5 * 160 * 120 + 64)
    assert set(m["seconds_per_frame"]) == {"track", "map", "global_ba"}


def test_run_writes_the_resolved_config(demo_run):
    _, out = demo_run
    cfg = load_config(out / "config.yaml")
    assert cfg == load_config(None, FAST)           # the --set overrides, resolved
    assert yaml.safe_load((out / "config.yaml").read_text())["tracking"]["iters"] == 5


def test_run_log_mentions_the_run(demo_run):
    _, out = demo_run
    log = (out / "log.txt").read_text()
    assert "6 frames" in log and "metrics" in log and "backend torch" in log


def test_eval_prints_metrics(demo_run, capsys):
    _, out = demo_run
    capsys.readouterr()
    assert main(["eval", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((out / "metrics.json").read_text())
    assert "ate" in printed


def test_eval_missing_run_folder(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "nothing")]) == 2
    assert "metrics.json not found" in capsys.readouterr().err


@pytest.mark.parametrize("setting, message", [
    ("tracking.iter=5", "did you mean 'iters'"),
    ("mapping.iters=many", "mapping.iters must be a number"),
    ("noequals", "key=value"),
])
def test_bad_set_returns_2_with_a_message(tmp_path, capsys, setting, message):
    rc = main(["run", "demo", "--out", str(tmp_path / "bad"), "--demo-frames", "2", "--quiet", "--set", setting])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("plgslam run: error:") and message in err
    assert not (tmp_path / "bad" / "trajectory.txt").exists()


def test_missing_dataset_folder_returns_2(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "no_such_dataset"), "--out", str(tmp_path / "o"), "--quiet", "--set", *FAST])
    assert rc == 2 and "plgslam run: error:" in capsys.readouterr().err


def test_parser_usage():
    p = build_parser()
    args = p.parse_args(["run", "demo", "--out", "x", "--frames", "3", "--set", "a=1", "b=2"])
    assert args.set == ["a=1", "b=2"] and args.frames == 3 and args.demo_frames == 100
    with pytest.raises(SystemExit) as e:
        p.parse_args(["run", "demo"])               # --out is required
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        p.parse_args([])                            # a command is required


def test_run_to_folder_on_a_dataset_object(tmp_path):
    ds = SyntheticScene(width=40, height=30, n_frames=5)
    m = run_to_folder(ds, tmp_path / "r", overrides=FAST, quiet=True, max_frames=4)
    assert m["frames"] == 4 and "ate" in m
    ts, poses = ev.load_trajectory_tum(tmp_path / "r" / "trajectory.txt")
    assert poses.shape == (4, 4, 4)
    assert (tmp_path / "r" / "groundtruth.txt").is_file()
    _, gt = ev.load_trajectory_tum(tmp_path / "r" / "groundtruth.txt")
    np.testing.assert_allclose(gt, ds.gt_poses()[:4], atol=1e-6)


def test_sensor_data_gets_the_real_depth_preset_unless_a_config_is_given(tmp_path):
    from test_datasets import make_tum
    from plgslam.config import load_config
    from plgslam.datasets import DatasetError, Intrinsics, open_dataset
    from plgslam.runner import choose_config
    folder = make_tum(tmp_path / "rgbd_dataset_freiburg1_xyz", n=2)
    tum = open_dataset(folder, intrinsics=Intrinsics(30, 30, 15.5, 11.5, 32, 24))
    real = load_config("real_depth")
    cfg, note = choose_config(tum, None, ["seed=3"])
    assert cfg.tracking == real.tracking and cfg.seed == 3 and "preset real_depth" in note
    for given in ("accurate", load_config(None, ["seed=4"])):     # an explicit config wins
        cfg, note = choose_config(tum, given)
        assert note is None and cfg.tracking == load_config(None).tracking
    cfg, note = choose_config(SyntheticScene(width=40, height=30, n_frames=2), None)
    assert note is None and cfg == load_config(None)
    with pytest.raises(DatasetError, match="intrinsics are for 640x480"):   # its fr1 intrinsics: no frame is read
        run_to_folder(folder, tmp_path / "r", overrides=FAST, quiet=True)
    first = (tmp_path / "r" / "log.txt").read_text().splitlines()[0]
    assert "tum data from a depth sensor: preset real_depth" in first
