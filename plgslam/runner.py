"""Run SLAM on a dataset into a run folder: trajectory (TUM), mesh (PLY), metrics, plots, config, log.

    plgslam.runner.run_to_folder("demo", "runs/demo")

A run folder belongs to one run (:mod:`plgslam.run_folder`: locked, refused when it holds
another run unless ``overwrite``). Ctrl-C stops after the frame in flight and writes the
checkpoint; a second Ctrl-C quits at once without writing. ``config.yaml`` is rewritten with
each checkpoint, so the two always agree.
"""
from __future__ import annotations

import contextlib
import json
import logging
import pathlib
import shutil
import signal
import sys
import threading
import time

import numpy as np
import yaml

from . import checkpoint as ckpt
from . import eval as ev
from . import run_folder
from . import scoring
from .config import SLAMConfig, data_preset, load_config, to_dict
from .datasets import format_of, open_dataset
from .progress import Phases
from .slam import SLAM


class _LogFile(logging.FileHandler):
    """log.txt; a record it cannot write (a full disk) is dropped, said once in one line on stderr,
    instead of a traceback per record."""

    said = False

    def handleError(self, record):
        err = sys.exc_info()[1]
        if not self.said:
            self.said = True
            print(f"plgslam: cannot write {self.baseFilename} ({getattr(err, 'strerror', None) or err}); "
                  "its messages are dropped", file=sys.stderr)


def _loggers(out: pathlib.Path, quiet: bool, verbose: bool = False) -> tuple[logging.Logger, logging.Logger]:
    """(messages: log file + stderr unless quiet, progress: log file only, and stderr if verbose)."""
    fh = _LogFile(out / "log.txt", mode="a")
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    loggers = []
    for name, to_stderr in ((f"plgslam.run.{out}", not quiet), (f"plgslam.run.{out}.progress", verbose and not quiet)):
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
    if slam is not None:                  # frames whose depth was ignored as off in unit or scale
        metrics["depth_outliers"] = len(slam.depth_outliers)
        metrics["depth_outlier_frames"] = list(slam.depth_outliers)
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


def write_outputs(out: pathlib.Path, result, metrics: dict, ate: dict | None = None) -> list[str]:
    """Trajectory (TUM), mesh (PLY), metrics (JSON) and plots; with GT poses also the alignment
    to them (alignment.txt) and the mesh in the GT frame (mesh_gt_frame.ply); ``ate`` as in
    :func:`evaluate`. Returns the names of the files written."""
    names = ["trajectory.txt", "metrics.json", "trajectory.png"]
    ev.save_trajectory_tum(out / "trajectory.txt", result.timestamps, result.poses)
    if len(result.mesh.faces):
        ev.save_mesh_ply(out / "mesh.ply", result.mesh)
        names.append("mesh.ply")
    ev.save_metrics_json(out / "metrics.json", metrics)
    a = trajectory_error(result) if ate is None else ate
    if a is not None:
        aligned = np.einsum("ij,njk->nik", a["transform"], result.poses)
        ev.save_trajectory_tum(out / "groundtruth.txt", result.timestamps, result.gt_poses)
        ev.plot_trajectory(out / "trajectory.png", aligned, result.gt_poses, a["errors_cm"])
        ev.plot_errors(out / "ate_over_time.png", result.timestamps, a["errors_cm"])
        names += ["groundtruth.txt", "ate_over_time.png"]
        scoring.write_alignment(out, scoring.pose_alignment(result.poses, result.gt_poses), result.mesh)
        names += [p for p in ("alignment.txt", "mesh_gt_frame.ply") if (out / p).is_file()]
    else:
        ev.plot_trajectory(out / "trajectory.png", result.poses, None, None)
    return names


CHECKPOINT = run_folder.CHECKPOINT
SPILL = run_folder.SPILL
SCORES = ("ate", "rpe", "mesh", "mesh_observed", "depth_l1")


@contextlib.contextmanager
def _interrupts(log):
    """While frames run, the first Ctrl-C sets ``stop["asked"]`` (the loop stops after the frame
    in flight); a second one, or one after the frames, sets ``stop["quit"]`` and raises
    KeyboardInterrupt at once."""
    stop = {"asked": False, "frames": True, "quit": False}
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop["asked"] or not stop["frames"]:
            stop["quit"] = True
            raise KeyboardInterrupt
        stop["asked"] = True
        log.warning("interrupt: stopping after this frame to write the checkpoint (Ctrl-C again: quit without it)")
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


class _Stop(Exception):
    """Raised between frames when Ctrl-C asked the run to stop."""


def _write_config(cfg: SLAMConfig, path: pathlib.Path) -> None:
    ckpt.atomic_write(path, lambda f: f.write(yaml.safe_dump(to_dict(cfg), sort_keys=False).encode()))


def choose_config(dataset, config=None, overrides=None) -> tuple[SLAMConfig, str | None]:
    """The run's config: ``config`` (a SLAMConfig, YAML path or preset name) with ``overrides``;
    without one, the preset of ``dataset``'s format (real depth sensors' or rendered depth's: see
    :data:`plgslam.config.DATA_PRESETS`) or the defaults. Also the line that says which preset
    was chosen from the data (None when none was)."""
    note = None
    if config is None and data_preset(format_of(dataset)) is not None:
        config = data_preset(format_of(dataset))
        note = f"plgslam: {format_of(dataset)} data: preset {config} (--config chooses another)"
    if isinstance(config, SLAMConfig):
        return (load_config(None, overrides, base=config) if overrides else config), note
    return load_config(config, overrides), note


def run_to_folder(data, out, config: SLAMConfig | str | None = None, overrides=None, quiet: bool = False,
                  max_frames: int | None = None, dataset_options: dict | None = None,
                  checkpoint_every: int = 25, resume: bool = False, overwrite: bool = False,
                  verbose: bool = False, viewer: str | None = None) -> dict:
    """Run SLAM on ``data`` (a dataset folder, 'demo', or an RGBDDataset) and write ``out``.

    A checkpoint is written every ``checkpoint_every`` frames, after the last frame, on Ctrl-C
    (after the frame in flight) and on an error between frames, so a stopped run loses at most
    that many frames; ``resume=True`` continues the run in ``out`` on the run's data (``data``
    may be None, else it must name the same), ``config`` and ``overrides`` changing settings on
    top of the checkpoint's (the log lists them). A new run needs an empty ``out`` or ``overwrite``.
    ``viewer``: 'live' or a .rrd file (:class:`plgslam.viewer.Viewer`)."""
    out = pathlib.Path(out)
    if checkpoint_every < 0 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"checkpoint_every must be >= 0 and max_frames >= 1, got {checkpoint_every} and {max_frames}")
    if resume:
        run_folder.check_resumable(out)    # again under the lock; not making a folder to refuse it
    else:                                  # bad settings and data stop before the folder is touched
        dataset = open_dataset(data, **(dataset_options or {})) if isinstance(data, (str, pathlib.Path)) else data
        cfg, note = choose_config(dataset, config, overrides)
    lock = run_folder.lock(out)
    try:
        removed = run_folder.prepare(out, resume, overwrite)
        log, file_log = _loggers(out, quiet, verbose)
        if not resume and note:
            log.info(note)
        if removed:
            log.info(f"removed the files of the earlier run in {out}: {', '.join(removed)}")
        if resume:
            slam, dataset, max_frames = _resume(out, data, config, overrides, log, max_frames, dataset_options)
        else:
            slam = SLAM(cfg)
            if isinstance(data, (str, pathlib.Path)):
                (out / "run.json").write_text(json.dumps({"data": str(data), "dataset_options": dataset_options or {},
                                                          "max_frames": max_frames}))
            _write_config(cfg, out / "config.yaml")
        _keep_spill_inside(slam, out)
        return _run(slam, dataset, out, log, file_log, quiet, max_frames, checkpoint_every, viewer)
    finally:
        shutil.rmtree(out / SPILL, ignore_errors=True)
        lock.close()


def _resume(out, given, config, overrides, log, max_frames, options):
    """(slam, dataset, max_frames) of the run in ``out``, ``config`` and ``overrides`` applied;
    the data ``given``, ``max_frames`` and dataset ``options``, where given, must be the run's."""
    try:
        meta = json.loads((out / "run.json").read_text())
        data, saved_opts, saved_max = meta["data"], meta["dataset_options"], meta["max_frames"]
    except (ValueError, KeyError, TypeError) as e:
        raise run_folder.RunFolderError(f"{out / 'run.json'} is damaged ({e}); the run cannot be resumed") from None
    if isinstance(given, (str, pathlib.Path)) and not _same_data(given, data):
        raise run_folder.RunFolderError(f"{out} holds a run on {data}, not on {given}; a resumed run keeps its data")
    differ = [f"{k}={v!r} (the run's: {saved_opts.get(k)!r})" for k, v in (options or {}).items() if saved_opts.get(k) != v]
    if max_frames is not None and max_frames != saved_max:
        differ.append(f"frames={max_frames} (the run's: {saved_max})")
    if differ:
        raise run_folder.RunFolderError(f"a resumed run keeps its data options; these differ: {', '.join(differ)}")
    saved = ckpt.saved_config(ckpt.read_meta(out / CHECKPOINT)[0]["config"])
    _write_config(saved, out / "config.yaml")             # the checkpoint's, until the next one is written
    spill = out / SPILL if saved.submaps.spill and not saved.submaps.spill_dir else None
    slam = SLAM.load(out / CHECKPOINT, overrides, config_file=config, spill_dir=spill)
    for change in ckpt.config_changes(saved, slam.cfg):
        log.warning(f"resume: setting changed from the checkpoint's: {change}")
    dataset = open_dataset(data, **saved_opts)
    log.info(f"resuming {out} at frame {len(slam.refs)}")
    return slam, dataset, saved_max


def _same_data(a, b) -> bool:
    """Whether dataset arguments ``a`` and ``b`` ('demo' or folders) name the same data."""
    if str(a) == str(b):
        return True
    return "demo" not in (str(a), str(b)) and pathlib.Path(a).resolve() == pathlib.Path(b).resolve()


def _keep_spill_inside(slam: SLAM, out: pathlib.Path) -> None:
    """With ``submaps.spill`` and no ``spill_dir``, the run's spill files go to ``out/spill``."""
    c = slam.cfg.submaps
    if c.spill and not c.spill_dir and slam.submaps.spill_dir is None:
        (out / SPILL).mkdir(exist_ok=True)
        slam.submaps.spill_dir = out / SPILL


def _run(slam, dataset, out, log, file_log, quiet, max_frames, checkpoint_every, viewer) -> dict:
    cfg = slam.cfg
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    log.info(f"plgslam: {dataset!r}, {n} frames -> {out}")
    log.info(f"device {slam.device}, backend {cfg.backend}; {slam.host_memory}; {slam.host_threads}")
    t0, start = time.perf_counter(), len(slam.refs)
    saved = {"frames": start if (out / CHECKPOINT).is_file() else None}

    def save():
        try:
            slam.save(out / CHECKPOINT)
        except OSError as e:
            kept = (f"the checkpoint of frame {saved['frames']} is kept (continue with --resume)"
                    if saved["frames"] is not None else "no checkpoint was written")
            err = ckpt.WriteError(f"{e}; {kept}")
            err.errno = e.errno
            raise err from None
        _write_config(slam.cfg, out / "config.yaml")
        saved["frames"] = len(slam.refs)

    gt = dataset.gt_poses() if getattr(dataset, "has_gt", False) else None
    phases = Phases(quiet)
    view = None
    if viewer is not None:
        from .viewer import Viewer
        view = Viewer(viewer)
    bar = phases.bar("frames", n, "frame", initial=start)

    def progress(i, total, s):
        if checkpoint_every and ((i + 1) % checkpoint_every == 0 or i + 1 == total):
            save()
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
        if stop["asked"]:
            raise _Stop
        if i + 1 == total:
            stop["frames"] = False          # the final global BA and meshing: Ctrl-C quits at once

    with _interrupts(log) as stop:
        stop["frames"] = start < n
        try:
            result = slam.run(dataset, max_frames=n, progress=progress,
                              phases=lambda name, unit: phases.callback(name, unit))
        except _Stop:
            save()
            log.info(f"interrupted after frame {len(slam.refs)}; checkpoint saved, continue with --resume")
            raise KeyboardInterrupt from None
        except KeyboardInterrupt:
            if not stop["quit"] and stop["frames"] and slam.resumable:     # raised between frames, not by us
                save()
                log.info(f"interrupted after frame {len(slam.refs)}; checkpoint saved, continue with --resume")
                raise
            log.info("quit without saving; " + (f"the checkpoint of frame {saved['frames']} is kept"
                                                  if saved["frames"] is not None else "no checkpoint was written"))
            raise
        except ckpt.WriteError as e:
            log.error(f"stopped: {e}")
            raise
        except Exception as e:
            note = ("the checkpoint was not updated (the error broke off a frame or the final steps); "
                    + (f"the one of frame {saved['frames']} is kept" if saved["frames"] is not None else "there is none"))
            if slam.resumable and stop["frames"]:
                try:
                    save()
                    note = "checkpoint saved, continue with --resume"
                except OSError as e2:
                    note = str(e2)
            log.error(f"stopped at frame {len(slam.refs)}: {e}; {note}")
            raise
        finally:
            if bar is not None:
                bar.close()
    save()
    if view is not None:
        view.finish(slam, result.mesh)
        view.close()
    log.info(f"tracked {n} frames in {time.perf_counter() - t0:.1f} s; evaluating")
    a = trajectory_error(result)
    metrics = evaluate(result, dataset, slam, ate=a, progress=phases.callback("evaluation", "step"))
    written = write_outputs(out, result, metrics, ate=a)
    file_log.info("metrics: " + json.dumps(ev.io.to_jsonable({k: v for k, v in metrics.items() if k in SCORES})))
    log.info(scoring.summary(metrics))
    kept = [name for name in ("run.json", "config.yaml", CHECKPOINT, "log.txt") if (out / name).is_file()]
    log.info(f"wrote {', '.join(sorted(written + kept))}")
    return metrics
