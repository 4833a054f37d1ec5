"""The viewer: a tiny run recorded to a .rrd file holds the camera, images, trajectory and mesh."""
import pytest

from plgslam.cli import main

rr = pytest.importorskip("rerun")

FAST = ["device=cpu", "backend=torch", "tracking.pixels=200", "tracking.iters=3", "mapping.pixels=400",
        "mapping.iters=3", "mapping.first_iters=20", "global_ba.final_rounds=0", "submaps.init_iters=10",
        "field.channels=8", "render.n_stratified=16", "mesh.voxel=0.1"]


def test_run_records_the_viewer_stream_to_a_file(tmp_path, monkeypatch):
    monkeypatch.setattr("plgslam.scoring.MESH_POINTS", 5000)
    rrd = tmp_path / "run.rrd"
    assert main(["run", "demo", "--out", str(tmp_path / "r"), "--demo-frames", "4", "--quiet",
                 "--viewer", str(rrd), "--set", *FAST]) == 0
    data = rrd.read_bytes()
    assert len(data) > 10_000
    for entity in (b"world/camera/rgb", b"world/camera/depth", b"rendered_depth", b"world/trajectory"):
        assert entity in data, entity


def test_viewer_records_the_final_mesh(tmp_path):
    import trimesh

    from plgslam.viewer import Viewer
    v = Viewer(str(tmp_path / "m.rrd"))
    v.finish(None, trimesh.creation.box())
    v.close()
    assert b"world/mesh" in (tmp_path / "m.rrd").read_bytes()


def test_viewer_refuses_a_target_that_is_no_rrd_file(tmp_path, capsys):
    assert main(["run", "demo", "--out", str(tmp_path / "r"), "--demo-frames", "2", "--quiet",
                 "--viewer", str(tmp_path / "x.txt")]) == 2
    assert "expected nothing (a live viewer) or a file ending in .rrd" in capsys.readouterr().err
