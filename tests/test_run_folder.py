"""Run folders under faults: Ctrl-C between frames, a full disk, a second run, a stale folder,
a resume with other settings, depth in the wrong unit. Tiny synthetic runs on the CPU."""
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest

from plgslam import checkpoint
from plgslam.cli import main
from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.run_folder import RunFolderError, lock
from plgslam.runner import CHECKPOINT, run_to_folder
from plgslam.slam import SLAM

TINY = ["device=cpu", "backend=torch", "field.channels=8", "field.geo_voxels=[0.24, 0.12]",
        "field.app_voxels=[0.24, 0.12]", "render.n_stratified=16", "tracking.pixels=100", "tracking.iters=2",
        "mapping.pixels=200", "mapping.iters=2", "mapping.first_iters=4", "global_ba.iters=1",
        "global_ba.final_rounds=0", "submaps.init_iters=2", "mesh.voxel=0.3"]
DEMO = {"width": 32, "height": 24, "n_frames": 4}


def _run(out, **kw):
    return run_to_folder("demo", out, overrides=TINY, quiet=True, dataset_options=DEMO, **kw)


def _folder(root, n=4):
    """The tiny scene's first ``n`` frames as a generic dataset folder (rgb/, depth/ in 1/5000 m)."""
    scene = SyntheticScene(width=32, height=24, n_frames=n)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(n):
        cv2.imwrite(str(root / f"rgb/{i:04d}.png"), cv2.cvtColor(scene[i].rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / f"depth/{i:04d}.png"), np.round(scene[i].depth * 5000).astype(np.uint16))
    K = scene.intrinsics
    (root / "intrinsics.txt").write_text(f"{K.fx} {K.fy} {K.cx} {K.cy} 5000\n")
    return root


def _sigint_in_frame(monkeypatch, frame: int, times: int = 1):
    """SLAM.track sends ``times`` SIGINTs to this process at the start of frame ``frame``."""
    real = SLAM.track

    def track(self, rgb, depth, timestamp=None):
        if len(self.refs) == frame:
            for _ in range(times):
                os.kill(os.getpid(), signal.SIGINT)
        return real(self, rgb, depth, timestamp)
    monkeypatch.setattr(SLAM, "track", track)


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """An uninterrupted run of the 4 frames, into a folder holding an earlier run (--overwrite)."""
    out = tmp_path_factory.mktemp("whole") / "run"
    out.mkdir()
    (out / "mesh.ply").write_text("an earlier run's mesh")
    (out / "checkpoint.pt").write_text("an earlier run's checkpoint")
    metrics = _run(out, checkpoint_every=0, overwrite=True)
    return out, metrics


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """The same run, Ctrl-C pressed during frame 1: it stops after that frame with a checkpoint."""
    out = tmp_path_factory.mktemp("ctrlc") / "run"
    with pytest.MonkeyPatch.context() as mp:
        _sigint_in_frame(mp, 1)
        with pytest.raises(KeyboardInterrupt):
            _run(out, checkpoint_every=0)
    return out


def test_overwrite_replaces_the_earlier_run(whole):
    out, metrics = whole
    assert metrics["frames"] == 4
    assert f"removed the files of the earlier run in {out}: checkpoint.pt, mesh.ply\n" in (out / "log.txt").read_text()
    assert len(SLAM.load(out / CHECKPOINT).refs) == 4            # the new checkpoint, not the old text
    assert not (out / "mesh.ply").is_file() or (out / "mesh.ply").read_bytes()[:3] == b"ply"


def test_ctrl_c_stops_after_the_frame_and_resume_equals_the_uninterrupted_run(tmp_path, whole, interrupted):
    out = tmp_path / "run"
    shutil.copytree(interrupted, out)
    assert len(SLAM.load(out / CHECKPOINT).refs) == 2              # frame 1 completed, not half done
    log = (out / "log.txt").read_text()
    assert "interrupted after frame 2; checkpoint saved" in log
    (out / "spill").mkdir(exist_ok=True)                            # what a killed run would leave
    (out / "spill" / "submap-0000.pt").write_bytes(b"stale")
    (out / ".checkpoint.pt.x1y2.tmp").write_bytes(b"stale")
    metrics = run_to_folder(None, out, quiet=True, resume=True, checkpoint_every=0)
    assert (out / "trajectory.txt").read_text() == (whole[0] / "trajectory.txt").read_text()
    assert metrics["ate"] == whole[1]["ate"]
    assert not (out / "spill").exists() and not list(out.glob(".*.tmp"))


def test_a_second_ctrl_c_quits_without_writing(tmp_path, monkeypatch):
    out = tmp_path / "run"
    _sigint_in_frame(monkeypatch, 1, times=2)
    with pytest.raises(KeyboardInterrupt):
        _run(out, checkpoint_every=1)
    assert len(SLAM.load(out / CHECKPOINT).refs) == 1              # the checkpoint of frame 0 only
    assert "quit without saving; the checkpoint of frame 1 is kept" in (out / "log.txt").read_text()


def test_resume_with_other_settings_is_explained_or_refused(tmp_path, interrupted, capsys):
    out = tmp_path / "run"
    shutil.copytree(interrupted, out)
    wide = tmp_path / "wide.yaml"
    wide.write_text("field:\n  channels: 16\n")
    assert main(["run", "demo", "--out", str(out), "--resume", "--config", str(wide), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "field.channels 8 -> 16" in err and "start a new run" in err and err.count("\n") == 1
    assert main(["run", "demo", "--out", str(out), "--resume", "--quiet", "--set", "mapping.iters=3",
                 "--set", "mesh.voxel=0.4"]) == 0
    log = (out / "log.txt").read_text()
    assert "setting changed from the checkpoint's: mapping.iters 2 -> 3" in log
    assert "mesh.voxel 0.3 -> 0.4" in log
    saved = checkpoint.saved_config(checkpoint.read_meta(out / CHECKPOINT)[0]["config"])
    assert load_config(out / "config.yaml") == saved and saved.mapping.iters == 3


def test_a_full_disk_is_one_line_and_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    """The third checkpoint's write fails with ENOSPC part way through."""
    real, saves = checkpoint.atomic_write, []

    class FullDisk:
        def __init__(self, f):
            self.f = f

        def __getattr__(self, name):
            return getattr(self.f, name)

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    def atomic_write(path, write):
        if path.name == CHECKPOINT:
            saves.append(path)
            if len(saves) == 3:
                return real(path, lambda f: write(FullDisk(f)))
        return real(path, write)
    monkeypatch.setattr(checkpoint, "atomic_write", atomic_write)
    out = tmp_path / "run"
    rc = main(["run", str(_folder(tmp_path / "seq")), "--out", str(out), "--checkpoint-every", "1", "--quiet",
               "--set", *TINY])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert err.startswith("plgslam run: error: cannot write") and "No space left on device" in err
    assert "the checkpoint of frame 2 is kept" in err
    assert len(SLAM.load(out / CHECKPOINT).refs) == 2
    assert not list(out.glob(".*.tmp"))                         # the partial file removed


def test_depth_in_another_unit_mid_run_is_flagged_and_counted(tmp_path):
    class OneFrameInCentimetres(SyntheticScene):
        def __getitem__(self, i):
            f = super().__getitem__(i)
            if i == 2:
                f.depth = f.depth * 100.0
            return f
    ds = OneFrameInCentimetres(width=32, height=24, n_frames=4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        metrics = run_to_folder(ds, tmp_path / "run", overrides=TINY, quiet=True)
    said = [str(w.message) for w in caught if "running median" in str(w.message)]
    assert len(said) == 1 and said[0].startswith("frame 2: median depth") and "ignored" in said[0]
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["depth_outliers"] == metrics["depth_outliers"] == 1 and saved["depth_outlier_frames"] == [2]
    assert metrics["tracking_failures"] == 1                   # its depth unused: the pose is predicted


def test_a_second_live_run_into_the_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    held = lock(out)
    try:
        assert main(["run", "demo", "--out", str(out), "--quiet", "--set", *TINY]) == 2
        err = capsys.readouterr().err
        assert f"is in use by another plgslam run (pid {os.getpid()})" in err and err.count("\n") == 1
    finally:
        held.close()
    assert not (out / "run.json").exists()


def test_the_lock_of_a_killed_run_does_not_block_its_resume(tmp_path):
    out = tmp_path / "run"
    hold = ("import pathlib, sys, time\nfrom plgslam.run_folder import lock\n"
            "f = lock(pathlib.Path(sys.argv[1]))\nprint('held', flush=True)\ntime.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunFolderError, match=f"pid {holder.pid}"):
            lock(out)
    finally:
        holder.kill()                                          # kill -9: no clean-up of its own
        holder.wait()
    lock(out).close()                                  # the system released its lock


def test_a_new_run_into_a_folder_holding_files_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "trajectory.txt").write_text("an earlier run\n")
    assert main(["run", "demo", "--out", str(out), "--quiet", "--set", *TINY]) == 2
    err = capsys.readouterr().err
    assert "is not empty (trajectory.txt)" in err and "--overwrite" in err and "--resume" in err
    assert (out / "trajectory.txt").read_text() == "an earlier run\n"


@pytest.mark.parametrize("where", ["file", "under-a-file"])
def test_an_unusable_out_is_one_line(tmp_path, capsys, where):
    (tmp_path / "f").write_text("x")
    out = tmp_path / "f" if where == "file" else tmp_path / "f" / "run"
    assert main(["run", "demo", "--out", str(out), "--quiet", "--set", *TINY]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("is a file, not a folder" in err if where == "file"
                                     else "cannot write the run folder" in err)


def test_resume_of_a_folder_without_a_run_is_one_line(tmp_path, capsys):
    assert main(["run", "demo", "--out", str(tmp_path), "--resume", "--quiet"]) == 2
    assert "holds no run to resume" in capsys.readouterr().err
    assert main(["run", "demo", "--out", str(tmp_path / "typo"), "--resume", "--quiet"]) == 2
    assert "holds no run to resume" in capsys.readouterr().err and not (tmp_path / "typo").exists()


def test_the_depth_outlier_frame_is_a_failure_and_the_run_goes_on():
    scene = SyntheticScene(width=32, height=24, n_frames=5)
    slam = SLAM(load_config(None, TINY), scene.intrinsics)
    for i in range(5):
        f = scene[i]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            slam.track(f.rgb, f.depth * (0.01 if i == 3 else 1.0), f.timestamp)   # one frame 100x too near
    assert slam.depth_outliers == [3] and 3 in slam.failures and 4 not in slam.failures
    assert np.isfinite(slam.trajectory()).all()


def test_resume_on_other_data_is_refused(tmp_path, interrupted, capsys):
    out = tmp_path / "run"
    shutil.copytree(interrupted, out)
    assert main(["run", str(tmp_path), "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"holds a run on demo, not on {tmp_path}" in err and err.count("\n") == 1
