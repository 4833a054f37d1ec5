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
from tqdm import tqdm

from . import eval as ev
from .config import SLAMConfig, load_config, save_config, sensor_preset
from .datasets import format_of, open_dataset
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


def evaluate(result, dataset, slam: SLAM | None = None, mesh_points: int = 200000, ate: dict | None = None) -> dict:
    """Metrics of a finished run: ATE when GT poses exist, mesh metrics when a GT mesh exists
    (``mesh``: GT frustum-culled, the published protocol; ``mesh_observed``: GT culled further to
    the surface the frames' depth observed, :func:`plgslam.eval.observed_mask`).
    ``ate`` is :func:`trajectory_error` of the run, when already computed."""
    metrics: dict = {"frames": int(len(result.poses)), "tracking_failures": len(result.tracking_failures),
                     "bad_frames_skipped": len(getattr(dataset, "bad_frames", []))}
    a = trajectory_error(result) if ate is None else ate
    if a is not None:
        metrics["ate"] = {k: a[k] for k in ("rmse_cm", "mean_cm", "median_cm", "max_cm")}
    gt_mesh = getattr(dataset, "gt_mesh", None)
    if gt_mesh is not None and len(result.mesh.faces) and a is not None:
        est = result.mesh.copy()
        est.apply_transform(a["transform"])              # compare in the GT frame
        intr = dataset.intrinsics
        keys = ("accuracy_cm", "completion_cm", "completion_ratio_pct")
        depths = (dataset[i].depth for i in range(len(result.gt_poses)))    # the GT surface the camera saw
        frustum, observed = ev.mesh_metrics_both(est, gt_mesh(), result.gt_poses, intr, depths, n_points=mesh_points)
        metrics["mesh"] = {k: frustum[k] for k in keys}
        metrics["mesh_observed"] = {k: observed[k] for k in keys}
    if slam is not None:
        n = max(len(result.poses), 1)
        metrics["seconds_per_frame"] = {k: v / n for k, v in slam.timings.items()}
        metrics["keyframes"] = len(slam.keyframes)
        metrics["keyframe_bytes"] = slam.keyframes.nbytes
        metrics["events"] = [{"frame": f, "event": e, "submap": m} for f, e, m in slam.events]
    return metrics


def write_outputs(out: pathlib.Path, result, metrics: dict, ate: dict | None = None) -> None:
    """Trajectory (TUM), mesh (PLY), metrics (JSON) and plots; ``ate`` as in :func:`evaluate`."""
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
    else:
        ev.plot_trajectory(out / "trajectory.png", result.poses, None, None)


CHECKPOINT = "checkpoint.pt"


def choose_config(dataset, config=None, overrides=None) -> tuple[SLAMConfig, str | None]:
    """The run's config: ``config`` (a SLAMConfig, YAML path or preset name) with ``overrides``;
    without one, the sensor preset of ``dataset``'s format (TUM, ScanNet, 7-Scenes, Azure: see
    :data:`plgslam.config.SENSOR_PRESETS`) or the defaults. Also the line that says which preset
    was chosen from the data (None when none was)."""
    note = None
    if config is None and sensor_preset(format_of(dataset)) is not None:
        config = sensor_preset(format_of(dataset))
        note = f"plgslam: {format_of(dataset)} data from a depth sensor: preset {config} (--config chooses another)"
    if isinstance(config, SLAMConfig):
        return (load_config(None, overrides, base=config) if overrides else config), note
    return load_config(config, overrides), note


def run_to_folder(data, out, config: SLAMConfig | str | None = None, overrides=None, quiet: bool = False,
                  max_frames: int | None = None, dataset_options: dict | None = None,
                  checkpoint_every: int = 25, resume: bool = False) -> dict:
    """Run SLAM on ``data`` (a dataset folder, 'demo', or an RGBDDataset) and write ``out``.

    A checkpoint is written every ``checkpoint_every`` frames, on Ctrl-C and on an error, so
    a stopped run loses at most that many frames; ``resume=True`` continues the run in ``out``
    (``data`` and the config then come from the run folder)."""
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
    dataset = data if hasattr(data, "intrinsics") else open_dataset(data, **(dataset_options or {}))
    if not resume:
        cfg, note = choose_config(dataset, config, overrides)
        if note:
            log.info(note)
        slam = SLAM(cfg)
        if isinstance(data, (str, pathlib.Path)):
            meta_path.write_text(json.dumps({"data": str(data), "dataset_options": dataset_options or {},
                                             "max_frames": max_frames}))
    save_config(cfg, out / "config.yaml")
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    log.info(f"plgslam: {dataset!r}, {n} frames -> {out}")
    log.info(f"device {slam.device}, backend {cfg.backend}")
    t0, start = time.perf_counter(), len(slam.refs)

    gt = dataset.gt_poses() if getattr(dataset, "has_gt", False) else None
    bar = None if quiet else tqdm(total=n, initial=start, unit="frame", dynamic_ncols=True, file=sys.stderr)

    def progress(i, total, s):
        if checkpoint_every and (i + 1) % checkpoint_every == 0:
            s.save(out / CHECKPOINT)
        status = {"submap": s.submaps.active, "kf": len(s.keyframes), "fail": len(s.failures)}
        if gt is not None and (i + 1) % 10 == 0 and i > 0 and np.isfinite(gt[:i + 1]).all():
            status["ATE_cm"] = f"{ev.ate(s.trajectory(), gt[:i + 1])['rmse_cm']:.2f}"
        if bar is not None:
            bar.update(1)
            bar.set_postfix(status, refresh=False)
        if (i + 1) % max(1, total // 20) == 0 or i + 1 == total:
            fps = (i + 1 - start) / (time.perf_counter() - t0)
            file_log.info(f"frame {i + 1}/{total}  {fps:.2f} frames/s  "
                          + "  ".join(f"{k} {v}" for k, v in status.items()))

    try:
        result = slam.run(dataset, max_frames=n, progress=progress)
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
    log.info(f"tracked {n} frames in {time.perf_counter() - t0:.1f} s; evaluating")
    a = trajectory_error(result)
    metrics = evaluate(result, dataset, slam, ate=a)
    write_outputs(out, result, metrics, ate=a)
    log.info("metrics: " + json.dumps({k: v for k, v in metrics.items() if k in ("ate", "mesh", "mesh_observed")}))
    log.info(f"wrote {', '.join(sorted(p.name for p in out.iterdir()))}")
    return metrics
