"""Checkpoints cannot run code, say what is wrong with a foreign, old or incompatible file, and
are written atomically (synced, a name of their own, a full disk keeps the previous one)."""
import errno
import io
import json
import os
import pickle
import zipfile

import numpy as np
import pytest
import torch

from plgslam import checkpoint
from plgslam.checkpoint import CheckpointError
from plgslam.cli import main
from plgslam.config import load_config
from plgslam.datasets import SyntheticScene
from plgslam.slam import SLAM

FAST = ["device=cpu", "backend=torch", "field.channels=8", "field.geo_voxels=[0.24, 0.12]",
        "field.app_voxels=[0.24, 0.12]", "render.n_stratified=16", "tracking.pixels=150", "tracking.iters=3",
        "mapping.pixels=300", "mapping.iters=3", "mapping.first_iters=5", "global_ba.iters=2",
        "submaps.init_iters=5", "mesh.voxel=0.25"]


class Payload:
    """Unpickling this runs a shell command that creates ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A checkpoint of two frames of a small scene."""
    scene = SyntheticScene(width=40, height=30, n_frames=3)
    slam = SLAM(load_config(None, FAST), scene.intrinsics)
    for i in range(2):
        slam.track(scene[i].rgb, scene[i].depth, scene[i].timestamp)
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint.pt"
    slam.save(path)
    return path, slam


def _evil_files(tmp_path, marker, saved_path):
    """name -> a file that runs the payload when unpickled without weights_only."""
    raw = tmp_path / "raw.pt"
    raw.write_bytes(pickle.dumps({"refs": Payload(marker)}))
    torch_file = tmp_path / "torch.pt"
    torch.save({"state": Payload(marker)}, torch_file)
    files = {"pickle": raw, "torch.save": torch_file}
    for member in ("state.pt", "submap-0000.pt"):          # our layout, one member replaced
        p = tmp_path / f"evil-{member}"
        with zipfile.ZipFile(saved_path) as src, zipfile.ZipFile(p, "w") as dst:
            for name in src.namelist():
                data = src.read(name)
                if name == member:
                    buf = io.BytesIO()
                    torch.save({"refs": [Payload(marker)], "cells": Payload(marker)}, buf)
                    data = buf.getvalue()
                dst.writestr(name, data)
        files[member] = p
    return files


def test_a_checkpoint_with_code_is_refused_by_slam_load(tmp_path, saved):
    marker = tmp_path / "payload-ran"
    for kind, path in _evil_files(tmp_path, marker, saved[0]).items():
        with pytest.raises(CheckpointError) as e:
            SLAM.load(path)
        assert str(path) in str(e.value) and "\n" not in str(e.value), kind
        assert not marker.exists(), f"{kind}: the payload ran"
    assert "could run code" in str(e.value)                     # the submap member: refused by weights_only


def test_a_checkpoint_with_code_is_refused_by_run_resume(tmp_path, capsys):
    marker = tmp_path / "payload-ran"
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"data": "demo", "dataset_options": {}, "max_frames": None}))
    torch.save(Payload(marker), out / "checkpoint.pt")
    assert main(["run", "demo", "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("plgslam run: error:") and "not a plgslam checkpoint" in err and err.count("\n") == 1
    assert not marker.exists()


def test_foreign_old_and_newer_files_get_one_line_each(tmp_path, saved):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    (tmp_path / "text.pt").write_text("hello")
    with zipfile.ZipFile(tmp_path / "old.pt", "w") as z:          # format 1: state.pt without meta.json
        z.writestr("state.pt", b"")
    meta, st, field_of = checkpoint.read(saved[0])
    checkpoint.write(tmp_path / "newer.pt", {**meta}, st, [field_of(0)])
    with zipfile.ZipFile(tmp_path / "newer.pt") as z:
        names = {n: z.read(n) for n in z.namelist()}
    with zipfile.ZipFile(tmp_path / "newer.pt", "w") as z:
        for n, data in names.items():
            z.writestr(n, json.dumps({**meta, "version": 99}) if n == "meta.json" else data)
    cases = {"foreign.pt": "PyTorch file without meta.json", "text.pt": "not a zip archive",
             "old.pt": "older plgslam (checkpoint format 1)", "newer.pt": "format 99; this plgslam reads format 2"}
    for name, message in cases.items():
        with pytest.raises(CheckpointError, match=message.replace("(", r"\(").replace(")", r"\)")):
            SLAM.load(tmp_path / name)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SLAM.load(tmp_path / "missing.pt")


def test_the_file_holds_json_metadata_and_plain_tensors(saved):
    path, slam = saved
    with zipfile.ZipFile(path) as z:
        meta = json.loads(z.read("meta.json"))
        assert sorted(z.namelist()) == ["meta.json", "state.pt", "submap-0000.pt"]
        for name in ("state.pt", "submap-0000.pt"):              # loads with weights_only=True
            torch.load(io.BytesIO(z.read(name)), weights_only=True)
    assert meta["format"] == "plgslam-checkpoint" and meta["version"] == 2 and meta["frames"] == 2
    assert load_config(None, FAST) == checkpoint.saved_config(meta["config"])
    back = SLAM.load(path)
    np.testing.assert_array_equal(back.trajectory(), slam.trajectory())


def test_other_field_sizes_are_named(saved):
    with pytest.raises(CheckpointError, match=r"field\.geo_voxels \(0\.24, 0\.12\) -> \(0\.24, 0\.06\); field\.channels 8 -> 16") as e:
        SLAM.load(saved[0], ["field.channels=16", "field.geo_voxels=[0.24, 0.06]"])
    assert "\n" not in str(e.value)
    assert SLAM.load(saved[0], ["mapping.iters=7"]).cfg.mapping.iters == 7      # other settings may change


def test_a_spill_file_with_code_is_refused(tmp_path):
    from plgslam.config import FieldConfig
    from plgslam.field import TriplaneField
    from plgslam.submaps import Submap
    cfg = FieldConfig(channels=4, geo_voxels=(0.5,), app_voxels=(0.5,))
    s = Submap(TriplaneField(torch.zeros(3), torch.ones(3), cfg, "torch"), torch.zeros(3, dtype=torch.float64), 0.5)
    s.spill(tmp_path / "submap-0000.pt")
    torch.save(Payload(tmp_path / "payload-ran"), tmp_path / "submap-0000.pt")
    with pytest.raises(OSError, match="cannot read the spilled submap"):
        s.field
    assert not (tmp_path / "payload-ran").exists()


def test_atomic_write_syncs_before_the_rename_and_cleans_up(tmp_path, monkeypatch):
    calls = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (calls.append(("replace", os.path.basename(a))), real_replace(a, b))[1])
    checkpoint.atomic_write(tmp_path / "checkpoint.pt", lambda f: f.write(b"new"))
    assert calls[0] == "fsync" and calls[1][0] == "replace"
    tmp_name = calls[1][1]
    assert tmp_name.startswith(".checkpoint.pt.") and tmp_name.endswith(".tmp")   # unique: mkstemp in the folder

    def full(f):
        f.write(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")
    with pytest.raises(OSError, match=r"^cannot write .*checkpoint.pt: No space left on device$") as e:
        checkpoint.atomic_write(tmp_path / "checkpoint.pt", full)
    assert e.value.errno == errno.ENOSPC
    assert (tmp_path / "checkpoint.pt").read_bytes() == b"new"                     # the last good one kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]       # no temporary file left


def test_a_retired_setting_in_a_checkpoint_is_named_when_dropped(saved):
    meta, _, _ = checkpoint.read(saved[0])
    old = {**meta["config"], "tracking": {**meta["config"]["tracking"], "fused": True}, "loop_closure": 1}
    with pytest.warns(UserWarning, match=r"settings loop_closure, tracking\.fused are not settings of this plgslam"):
        cfg = checkpoint.saved_config(old)
    assert cfg == load_config(None, FAST)
