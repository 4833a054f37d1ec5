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
from .config import SLAMConfig, load_config, save_config
from .datasets import open_dataset
from .slam import SLAM


def _logger(out: pathlib.Path, quiet: bool) -> logging.Logger:
    log = logging.getLogger(f"plgslam.run.{out}")
    log.handlers.clear()
    log.setLevel(logging.INFO)
    log.propagate = False
    fh = logging.FileHandler(out / "log.txt", mode="a")
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(fh)
    if not quiet:
        sh = logging.StreamHandler(sys.stderr)
        sh.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(sh)
    return log


def evaluate(result, dataset, slam: SLAM | None = None, mesh_points: int = 200000) -> dict:
    """Metrics of a finished run: ATE when GT poses exist, mesh metrics when a GT mesh exists."""
    metrics: dict = {"frames": int(len(result.poses)), "tracking_failures": len(result.tracking_failures)}
    if result.gt_poses is not None and np.isfinite(result.gt_poses).all() and len(result.poses) > 1:
        a = ev.ate(result.poses, result.gt_poses)
        metrics["ate"] = {k: a[k] for k in ("rmse_cm", "mean_cm", "median_cm", "max_cm")}
    gt_mesh = getattr(dataset, "gt_mesh", None)
    if gt_mesh is not None and len(result.mesh.faces) and metrics.get("ate"):
        # compare in the GT frame: move the estimated mesh with the ATE alignment
        T = ev.ate(result.poses, result.gt_poses)["transform"]
        est = result.mesh.copy()
        est.apply_transform(T)
        intr = dataset.intrinsics
        m = ev.mesh_metrics(est, gt_mesh(), poses=result.gt_poses, intrinsics=intr, n_points=mesh_points)
        metrics["mesh"] = {k: m[k] for k in ("accuracy_cm", "completion_cm", "completion_ratio_pct")}
    if slam is not None:
        n = max(len(result.poses), 1)
        metrics["seconds_per_frame"] = {k: v / n for k, v in slam.timings.items()}
        metrics["keyframes"] = len(slam.keyframes)
        metrics["keyframe_bytes"] = slam.keyframes.nbytes
        metrics["events"] = [{"frame": f, "event": e, "submap": m} for f, e, m in slam.events]
    return metrics


def write_outputs(out: pathlib.Path, result, metrics: dict) -> None:
    ev.save_trajectory_tum(out / "trajectory.txt", result.timestamps, result.poses)
    if len(result.mesh.faces):
        ev.save_mesh_ply(out / "mesh.ply", result.mesh)
    ev.save_metrics_json(out / "metrics.json", metrics)
    if result.gt_poses is not None and "ate" in metrics:
        a = ev.ate(result.poses, result.gt_poses)
        aligned = np.einsum("ij,njk->nik", a["transform"], result.poses)
        ev.save_trajectory_tum(out / "groundtruth.txt", result.timestamps, result.gt_poses)
        ev.plot_trajectory(out / "trajectory.png", aligned, result.gt_poses, a["errors_cm"])
        ev.plot_errors(out / "ate_over_time.png", result.timestamps, a["errors_cm"])
    else:
        ev.plot_trajectory(out / "trajectory.png", result.poses, None, None)


CHECKPOINT = "checkpoint.pt"


def run_to_folder(data, out, config: SLAMConfig | str | None = None, overrides=None, quiet: bool = False,
                  max_frames: int | None = None, dataset_options: dict | None = None,
                  checkpoint_every: int = 25, resume: bool = False) -> dict:
    """Run SLAM on ``data`` (a dataset folder, 'demo', or an RGBDDataset) and write ``out``.

    A checkpoint is written every ``checkpoint_every`` frames, on Ctrl-C and on an error, so
    a stopped run loses at most that many frames; ``resume=True`` continues the run in ``out``
    (``data`` and the config then come from the run folder)."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = _logger(out, quiet)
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

    def progress(i, total, s):
        if checkpoint_every and (i + 1) % checkpoint_every == 0:
            s.save(out / CHECKPOINT)
        if quiet or (i + 1) % max(1, total // 20) and i + 1 != total:
            return
        fps = (i + 1 - start) / (time.perf_counter() - t0)
        log.info(f"frame {i + 1}/{total}  {fps:.2f} frames/s  submap {s.submaps.active}  keyframes "
                 f"{len(s.keyframes)}  failures {len(s.failures)}")

    try:
        result = slam.run(dataset, max_frames=n, progress=progress)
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
    metrics = evaluate(result, dataset, slam)
    write_outputs(out, result, metrics)
    log.info("metrics: " + json.dumps({k: v for k, v in metrics.items() if k in ("ate", "mesh")}))
    log.info(f"wrote {', '.join(sorted(p.name for p in out.iterdir()))}")
    return metrics
