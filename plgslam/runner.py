"""Run SLAM on a dataset into a run folder: trajectory (TUM), mesh (PLY), metrics, plots, config, log.

    plgslam.runner.run_to_folder("demo", "runs/demo")
"""
from __future__ import annotations

import json
import logging
import pathlib
import sys
import time

import numpy as np

from . import eval as ev
from . import scoring
from .config import SLAMConfig, load_config, save_config
from .datasets import open_dataset
from .progress import Phases
from .slam import SLAM


def _loggers(out: pathlib.Path, quiet: bool) -> tuple[logging.Logger, logging.Logger]:
    """(messages: log file + stderr unless quiet, progress: log file only)."""
    fh = logging.FileHandler(out / "log.txt", mode="a")
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    loggers = []
    for name, to_stderr in ((f"plgslam.run.{out}", not quiet), (f"plgslam.run.{out}.progress", False)):
        log = logging.getLogger(name)
        log.handlers.clear()
        log.setLevel(logging.INFO)
        log.propagate = False
        log.addHandler(fh)
        if to_stderr:
            sh = logging.StreamHandler(sys.stderr)
            sh.setFormatter(logging.Formatter("%(message)s"))
            log.addHandler(sh)
        loggers.append(log)
    return loggers[0], loggers[1]


def trajectory_error(result) -> dict | None:
    """ATE of a run against its GT poses (None without usable GT)."""
    if result.gt_poses is None or not np.isfinite(result.gt_poses).all() or len(result.poses) < 2:
        return None
    return ev.ate(result.poses, result.gt_poses)


def evaluate(result, dataset, slam: SLAM | None = None, mesh_points: int | None = None,
             ate: dict | None = None, progress=None) -> dict:
    """Metrics of a finished run (:func:`plgslam.scoring.score`): ATE and RPE when GT poses exist,
    mesh metrics when a GT mesh exists (the dataset's own, or Replica's / ScanNet's found beside
    its folder; ``mesh``: GT frustum-culled, the published protocol; ``mesh_observed``: GT culled
    further to the surface the frames' depth observed), depth L1 on keyframes when ``slam`` is given.
    ``ate`` is :func:`trajectory_error` of the run, when already computed; ``mesh_points`` default
    :data:`plgslam.scoring.MESH_POINTS`; ``progress(done, total)``."""
    metrics: dict = {"frames": int(len(result.poses)), "tracking_failures": len(result.tracking_failures),
                     "bad_frames_skipped": len(getattr(dataset, "bad_frames", []))}
    a = trajectory_error(result) if ate is None else ate
    traj = None if a is None else (scoring.trajectory_scores(result.poses, result.gt_poses)[0], a)
    gt_mesh = scoring.gt_mesh_of(dataset)
    n = len(result.poses)
    depths = lambda: (dataset[i].depth for i in range(n))      # noqa: E731  the GT surface the camera saw
    scores, _ = scoring.score(result.poses, result.gt_poses, result.mesh, gt_mesh, dataset.intrinsics, depths,
                              slam, mesh_points or scoring.MESH_POINTS, progress,
                              traj=traj if traj is not None else False)
    metrics.update(scores)
    if slam is not None:
        n = max(len(result.poses), 1)
        metrics["seconds_per_frame"] = {k: v / n for k, v in slam.timings.items()}
        metrics["keyframes"] = len(slam.keyframes)
        metrics["keyframe_bytes"] = slam.keyframes.nbytes
        metrics["events"] = [{"frame": f, "event": e, "submap": m} for f, e, m in slam.events]
    return metrics


def write_outputs(out: pathlib.Path, result, metrics: dict, ate: dict | None = None) -> None:
    """Trajectory (TUM), mesh (PLY), metrics (JSON) and plots; with GT poses also the alignment
    to them (alignment.txt) and the mesh in the GT frame (mesh_gt_frame.ply); ``ate`` as in
    :func:`evaluate`."""
    ev.save_trajectory_tum(out / "trajectory.txt", result.timestamps, result.poses)
    if len(result.mesh.faces):
        ev.save_mesh_ply(out / "mesh.ply", result.mesh)
    ev.save_metrics_json(out / "metrics.json", metrics)
    a = trajectory_error(result) if ate is None else ate
    if a is not None:
        aligned = np.einsum("ij,njk->nik", a["transform"], result.poses)
        ev.save_trajectory_tum(out / "groundtruth.txt", result.timestamps, result.gt_poses)
        ev.plot_trajectory(out / "trajectory.png", aligned, result.gt_poses, a["errors_cm"])
        ev.plot_errors(out / "ate_over_time.png", result.timestamps, a["errors_cm"])
        scoring.write_alignment(out, scoring.pose_alignment(result.poses, result.gt_poses), result.mesh)
    else:
        ev.plot_trajectory(out / "trajectory.png", result.poses, None, None)


CHECKPOINT = "checkpoint.pt"
SCORES = ("ate", "rpe", "mesh", "mesh_observed", "depth_l1")


def run_to_folder(data, out, config: SLAMConfig | str | None = None, overrides=None, quiet: bool = False,
                  max_frames: int | None = None, dataset_options: dict | None = None,
                  checkpoint_every: int = 25, resume: bool = False, viewer: str | None = None) -> dict:
    """Run SLAM on ``data`` (a dataset folder, 'demo', or an RGBDDataset) and write ``out``.

    A checkpoint is written every ``checkpoint_every`` frames, on Ctrl-C and on an error, so
    a stopped run loses at most that many frames; ``resume=True`` continues the run in ``out``
    (``data`` and the config then come from the run folder). ``viewer``: 'live' or a .rrd file
    (:class:`plgslam.viewer.Viewer`)."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log, file_log = _loggers(out, quiet)
    meta_path = out / "run.json"
    if resume:
        if not (out / CHECKPOINT).is_file() or not meta_path.is_file():
            raise FileNotFoundError(f"{out} holds no checkpoint to resume ({CHECKPOINT} and run.json)")
        meta = json.loads(meta_path.read_text())
        data, dataset_options, max_frames = meta["data"], meta["dataset_options"], meta["max_frames"]
        slam = SLAM.load(out / CHECKPOINT, overrides)
        cfg = slam.cfg
        log.info(f"resuming {out} at frame {len(slam.refs)}")
    else:
        cfg = config if isinstance(config, SLAMConfig) else load_config(config, overrides)
        if isinstance(config, SLAMConfig) and overrides:
            cfg = load_config(None, overrides, base=config)
        slam = SLAM(cfg)
        if isinstance(data, (str, pathlib.Path)):
            meta_path.write_text(json.dumps({"data": str(data), "dataset_options": dataset_options or {},
                                             "max_frames": max_frames}))
    save_config(cfg, out / "config.yaml")
    dataset = data if hasattr(data, "intrinsics") else open_dataset(data, **(dataset_options or {}))
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    log.info(f"plgslam: {dataset!r}, {n} frames -> {out}")
    log.info(f"device {slam.device}, backend {cfg.backend}")
    t0, start = time.perf_counter(), len(slam.refs)

    gt = dataset.gt_poses() if getattr(dataset, "has_gt", False) else None
    phases = Phases(quiet)
    view = None
    if viewer is not None:
        from .viewer import Viewer
        view = Viewer(viewer)
    bar = phases.bar("frames", n, "frame", initial=start)

    def progress(i, total, s):
        if checkpoint_every and (i + 1) % checkpoint_every == 0:
            s.save(out / CHECKPOINT)
        status = {"submap": s.submaps.active, "kf": len(s.keyframes), "fail": len(s.failures)}
        if gt is not None and (i + 1) % 10 == 0 and i > 0 and np.isfinite(gt[:i + 1]).all():
            status["ATE_cm"] = f"{ev.ate(s.trajectory(), gt[:i + 1])['rmse_cm']:.2f}"
        if view is not None:
            view.frame(i, s, dataset[i])
        if bar is not None:
            bar.update(1)
            bar.set_postfix(status, refresh=False)
            if i + 1 == total:                 # the later phases have bars of their own
                bar.close()
        if (i + 1) % max(1, total // 20) == 0 or i + 1 == total:
            fps = (i + 1 - start) / (time.perf_counter() - t0)
            file_log.info(f"frame {i + 1}/{total}  {fps:.2f} frames/s  "
                          + "  ".join(f"{k} {v}" for k, v in status.items()))

    try:
        result = slam.run(dataset, max_frames=n, progress=progress,
                          phases=lambda name, unit: phases.callback(name, unit))
        if bar is not None:
            bar.close()
    except KeyboardInterrupt:
        slam.save(out / CHECKPOINT)
        log.info(f"interrupted at frame {len(slam.refs)}; checkpoint saved, continue with --resume")
        raise
    except Exception as e:
        slam.save(out / CHECKPOINT)
        log.error(f"stopped at frame {len(slam.refs)}: {e}; checkpoint saved, continue with --resume")
        raise
    slam.save(out / CHECKPOINT)
    if view is not None:
        view.finish(slam, result.mesh)
        view.close()
    log.info(f"tracked {n} frames in {time.perf_counter() - t0:.1f} s; evaluating")
    a = trajectory_error(result)
    metrics = evaluate(result, dataset, slam, ate=a, progress=phases.callback("evaluation", "step"))
    write_outputs(out, result, metrics, ate=a)
    file_log.info("metrics: " + json.dumps(ev.io.to_jsonable({k: v for k, v in metrics.items() if k in SCORES})))
    log.info(scoring.summary(metrics))
    log.info(f"wrote {', '.join(sorted(p.name for p in out.iterdir()))}")
    return metrics
