"""A run folder belongs to one run. A lock (``.lock``, released by the system when the process
ends, however it ends) refuses a second live run into it, and a killed run does not block
its own resume; a new run refuses a folder holding files unless ``overwrite``, which removes
the files a run writes (:data:`RUN_FILES`), so that no stale file is taken for the new run's.
"""
from __future__ import annotations

import os
import pathlib
import shutil

CHECKPOINT = "checkpoint.pt"
LOCK = ".lock"
SPILL = "spill"                      #: the run's spill files (submaps.spill with no spill_dir), removed at its end
#: the files a run writes: ``overwrite`` removes these (and SPILL, leftover temporary files) only
RUN_FILES = ("checkpoint.pt", "run.json", "config.yaml", "log.txt", "trajectory.txt", "groundtruth.txt",
             "mesh.ply", "metrics.json", "trajectory.png", "ate_over_time.png", "alignment.txt", "mesh_gt_frame.ply")


class RunFolderError(ValueError):
    """A run folder that cannot be used: not writable, a file, busy with another run, or holding one."""


def lock(out: pathlib.Path):
    """Create ``out`` and take its lock; returns the open lock file (not locked where the system has no flock)."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        f = open(out / LOCK, "a+")
    except OSError as e:
        raise RunFolderError(f"cannot write the run folder {out}: {e.strerror or e}") from None
    try:
        import fcntl
    except ImportError:                   # no flock (Windows): no guard against a second run
        return f
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        pid = f.read().strip() or "?"
        f.close()
        raise RunFolderError(f"{out} is in use by another plgslam run (pid {pid}); wait for it to end "
                             "or choose another --out") from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def clear(out: pathlib.Path, names=RUN_FILES) -> list[str]:
    """Remove ``names``, the spill folder and temporary files of an earlier run from ``out``
    (under its lock); returns what was removed."""
    gone = []
    for p in out.iterdir():
        if p.name in names or p.name == SPILL or (p.name.startswith(".") and p.name.endswith(".tmp")):
            shutil.rmtree(p) if p.is_dir() else p.unlink()
            gone.append(p.name)
    return sorted(gone)


def check_resumable(out: pathlib.Path) -> None:
    """RunFolderError unless ``out`` holds a run to resume."""
    if not (out / CHECKPOINT).is_file() or not (out / "run.json").is_file():
        raise RunFolderError(f"{out} holds no run to resume ({CHECKPOINT} and run.json)")


def prepare(out: pathlib.Path, resume: bool, overwrite: bool) -> list[str]:
    """Check ``out`` for the kind of run (under its lock); returns the old files removed."""
    if resume:
        check_resumable(out)
        return clear(out, ())                        # leftovers of a killed run only
    held = sorted(p.name for p in out.iterdir() if p.name != LOCK)
    if held and not overwrite:
        shown = ", ".join(held[:6]) + (", ..." if len(held) > 6 else "")
        raise RunFolderError(f"{out} is not empty ({shown}); continue its run with --resume, replace it "
                             "with --overwrite, or choose another --out")
    return clear(out)
