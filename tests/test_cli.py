"""The runner and the ``plgslam`` command: run (demo and a dataset object), eval, errors."""
import json
import subprocess
import sys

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
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("plgslam.scoring.MESH_POINTS", 20000)      # the default 1M is for real scores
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
    assert cfg == load_config("rendered_depth", FAST)   # the demo's preset and the --set overrides, resolved
    assert yaml.safe_load((out / "config.yaml").read_text())["tracking"]["iters"] == 5


def test_run_log_mentions_the_run(demo_run):
    _, out = demo_run
    log = (out / "log.txt").read_text()
    assert "6 frames" in log and "metrics" in log and "backend torch" in log


def test_run_scores_rpe_depth_l1_and_writes_the_alignment(demo_run):
    _, out = demo_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["rpe"]["pairs"] == 5 and 0 <= m["rpe"]["trans_rmse_cm"] < 10
    # measured 25.9 cm over the 2 keyframes of this tiny, young map (2.4 cm on `make demo`'s)
    assert m["depth_l1"]["keyframes"] == 2 and 0 < m["depth_l1"]["mean_cm"] < 60
    A = np.loadtxt(out / "alignment.txt")
    assert A.shape == (4, 4) and np.allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-6)


def test_eval_recomputes_the_metrics(demo_run, capsys):
    _, out = demo_run
    before = json.loads((out / "metrics.json").read_text())
    capsys.readouterr()
    assert main(["eval", str(out), "--points", "20000", "--quiet"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((out / "metrics.json").read_text())
    assert printed["ate"] == pytest.approx(before["ate"], abs=1e-5)           # the TUM file's 7 digits
    assert printed["depth_l1"]["mean_cm"] == pytest.approx(before["depth_l1"]["mean_cm"], rel=1e-4)
    assert printed["keyframes"] == before["keyframes"]                        # the run's other entries stay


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
    args = p.parse_args(["run", "demo", "--out", "x", "--frames", "3", "--set", "a=1", "b=2", "--set", "c=3"])
    assert args.set == ["a=1", "b=2", "c=3"] and args.frames == 3     # --set repeatable
    assert args.demo_frames is None                 # 100 for a new run, the run's own for --resume
    with pytest.raises(SystemExit) as e:
        p.parse_args(["run", "demo"])               # --out is required
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        p.parse_args([])                            # a command is required


@pytest.mark.slow
def test_run_to_folder_on_a_dataset_object(tmp_path):
    ds = SyntheticScene(width=40, height=30, n_frames=5)
    m = run_to_folder(ds, tmp_path / "r", overrides=FAST, quiet=True, max_frames=4)
    assert m["frames"] == 4 and "ate" in m
    ts, poses = ev.load_trajectory_tum(tmp_path / "r" / "trajectory.txt")
    assert poses.shape == (4, 4, 4)
    assert (tmp_path / "r" / "groundtruth.txt").is_file()
    _, gt = ev.load_trajectory_tum(tmp_path / "r" / "groundtruth.txt")
    np.testing.assert_allclose(gt, ds.gt_poses()[:4], atol=1e-6)


def test_data_gets_its_preset_real_or_rendered_depth_unless_a_config_is_given(tmp_path):
    from test_datasets import make_folder, make_replica, make_tum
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
    cfg, note = choose_config(SyntheticScene(width=40, height=30, n_frames=2), None)   # rendered depth
    assert "synthetic data: preset rendered_depth" in note and cfg == load_config("rendered_depth")
    assert not cfg.mapping.optimize_poses and not cfg.global_ba.optimize_poses and cfg.tracking.refine_iters == 0
    cfg, note = choose_config(open_dataset(make_replica(tmp_path / "room0")), None)
    assert "replica data: preset rendered_depth" in note and cfg == load_config("rendered_depth")
    cfg, note = choose_config(open_dataset(make_folder(tmp_path / "own")), None)    # unknown sensor: the paper's
    assert note is None and cfg == load_config(None)
    with pytest.raises(DatasetError, match="intrinsics are for 640x480"):   # its fr1 intrinsics: no frame is read
        run_to_folder(folder, tmp_path / "r", overrides=FAST, quiet=True)
    first = (tmp_path / "r" / "log.txt").read_text().splitlines()[0]
    assert "tum data: preset real_depth" in first


@pytest.mark.parametrize("args, message", [
    ("--resize 0", "argument --resize: must be > 0 and finite, got 0"),
    ("--resize inf", "argument --resize: must be > 0 and finite, got inf"),
    ("--resize -1", "argument --resize: must be > 0"), ("--stride 0", "argument --stride: must be > 0, got 0"),
    ("--frames 0", "argument --frames: must be > 0"), ("--frames 2.5", "argument --frames: expected an integer"),
    ("--demo-frames -3", "argument --demo-frames: must be > 0"),
    ("--checkpoint-every -1", "argument --checkpoint-every: must be >= 0"),
    ("--resume --overwrite", "argument --overwrite: not allowed with argument --resume"),
])
def test_bad_arguments_are_refused_when_parsed(capsys, args, message):
    with pytest.raises(SystemExit) as e:
        main(["run", "demo", "--out", "x", *args.split()])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1
    assert err.startswith(f"plgslam run: error: {message}") and "--help" in err


def test_version_and_python_m(capsys):
    from plgslam import __version__
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"plgslam {__version__}"
    done = subprocess.run([sys.executable, "-m", "plgslam", "--version"], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == f"plgslam {__version__}"


def test_bench_is_not_a_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench"])
    assert e.value.code == 2 and "invalid choice: 'bench'" in capsys.readouterr().err


def test_errors_are_one_line_and_debug_shows_the_traceback(tmp_path, capsys):
    (tmp_path / "foreign.pt").write_bytes(b"not a checkpoint")
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"data": "demo", "dataset_options": {}, "max_frames": None}))
    (out / "checkpoint.pt").write_bytes(b"not a checkpoint")
    argv = ["run", "demo", "--out", str(out), "--resume", "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err == f"plgslam run: error: {out / 'checkpoint.pt'} is not a plgslam checkpoint (not a zip archive)\n"
    from plgslam.checkpoint import CheckpointError
    with pytest.raises(CheckpointError):
        main(argv + ["--debug"])


def test_verbose_shows_the_progress_lines(tmp_path, capsys):
    from plgslam.runner import _loggers
    for verbose, shown in ((False, False), (True, True)):
        _, progress = _loggers(tmp_path, quiet=False, verbose=verbose)
        progress.info("frame 3/9")
        assert ("frame 3/9" in capsys.readouterr().err) == shown
    assert (tmp_path / "log.txt").read_text().count("frame 3/9") == 2      # always in the log


def test_ctrl_c_returns_130_with_the_resume_command(monkeypatch, capsys):
    import plgslam.runner

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(plgslam.runner, "run_to_folder", interrupted)
    assert main(["run", "data/seq", "--out", "runs/x", "--quiet"]) == 130
    assert capsys.readouterr().err == ("plgslam run: interrupted; continue with: "
                                       "plgslam run data/seq --out runs/x --resume\n")


def test_a_log_file_that_cannot_be_written_is_said_once(tmp_path, capsys):
    import errno
    from plgslam.runner import _loggers

    class FullDisk:
        def write(self, text):
            raise OSError(errno.ENOSPC, "No space left on device")

        def flush(self):
            pass
    log, progress = _loggers(tmp_path, quiet=True)
    log.handlers[0].stream.close()
    log.handlers[0].stream = FullDisk()
    for _ in range(3):
        log.info("a message")
        progress.info("frame 1/2")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "log.txt (No space left on device); its messages are dropped" in err
