"""The submap manager (PLGSLAM Sec. 3.1): the list of submaps, which one is active, the switching
rule, and the growth of the active field to what the camera observes.

Each submap is a :class:`TriplaneField` over its own box: a core cube of edge ``size`` centred on
the camera position at its creation, extended by ``margin`` on every side, so neighbouring submaps
overlap. When the tracked camera leaves the active core (by more than ``hysteresis``), the active
submap is frozen (moved to host memory, no optimiser state) and a submap whose core contains the
camera is re-activated, or a new one is allocated. With ``spill``, a frozen submap that is not in
use lives in a file instead of host memory, and is read back whenever it is used. A run's spill
folder is removed when its manager goes; one left by a killed process is removed by the next
manager that makes a spill folder in the same place (each live folder holds a lock that the
system releases when its process ends).
"""
from __future__ import annotations

import pathlib
import shutil
import tempfile
import time
import weakref

import torch

from ..config import FieldConfig, SubmapConfig
from ..field import TriplaneField
from ..keyframes import backproject
from .fusion import FusedField
from .storage import Submap


class SubmapManager:
    """The list of submaps, which one is active, the switching rule and the growth of the active
    field (``bounds_margin`` metres around what a view observes, ``grow_slack`` further on a side
    that grows)."""

    def __init__(self, cfg: SubmapConfig, field_cfg: FieldConfig, backend: str, device, generator=None,
                 bounds_margin: float = 1.0, grow_slack: float = 0.5):
        self.cfg, self.field_cfg, self.backend = cfg, field_cfg, backend
        self.bounds_margin, self.grow_slack = bounds_margin, grow_slack
        self.device = torch.device(device)
        self.gen = generator
        self.submaps: list[Submap] = []
        self.active = -1
        self.spill_dir: pathlib.Path | None = None   #: with ``spill``: this run's folder of spill files
        self.spilled, self.spill_s = 0, 0.0  #: spill files written, seconds it took

    def __len__(self) -> int:
        return len(self.submaps)

    @property
    def field(self) -> TriplaneField:
        return self.submaps[self.active].field

    def state_dict(self, fields: bool = True) -> dict:
        """``{"submaps": [{"centre", "half"} (with ``fields``: and "cells", "state")], "active"}``."""
        return {"submaps": [{**(s.saved_state() if fields else {}), "centre": s.centre, "half": s.half}
                            for s in self.submaps], "active": self.active}

    def load_state_dict(self, st: dict, field_of=None) -> None:
        """Restore :meth:`state_dict` into this empty manager; ``field_of``: i -> submap i's
        ``{"cells", "state"}`` when ``st`` holds no fields. The frozen submaps are put away one
        at a time (to host memory, or with ``spill`` to their files), the active one is on the device."""
        self.active = st["active"]
        for i, sm in enumerate(st["submaps"]):
            saved = sm if field_of is None else field_of(i)
            f = TriplaneField.from_state(saved["cells"], saved["state"], self.field_cfg, self.backend)
            self.submaps.append(Submap(f, sm["centre"], sm["half"]))
            if i != self.active:
                self.put_away(i)
        if self.submaps:
            self.field.to(self.device)

    def allocate(self, position: torch.Tensor) -> int:
        """A new submap centred at ``position`` (3,); returns its index (now active). With
        ``inherit`` it starts from the active one (:meth:`TriplaneField.inherit`)."""
        c = position.detach().cpu().double()
        half = self.cfg.size / 2
        ext = half + self.cfg.margin
        f = TriplaneField(c - ext, c + ext, self.field_cfg, self.backend, generator=self.gen).to(self.device)
        if self.cfg.inherit and self.active >= 0:
            f.inherit(self.field)
        self.submaps.append(Submap(f, c, half))
        try:
            self._activate(len(self.submaps) - 1)
        except OSError:                                        # the frozen one could not be spilled
            self.submaps.pop()
            raise
        return self.active

    def start(self, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor, frame: int) -> None:
        """The first map, from frame ``frame`` (depth (H, W), pose T_wc (4, 4)): a submap at the
        camera, or with submaps off one field over the observed bounds (grown later)."""
        if not bool((depth > 0).any()):
            raise ValueError(f"frame {frame}: the first frame has no valid depth; cannot start the map")
        if self.cfg.enabled:
            self.allocate(T[:3, 3])
            return
        bounds = self.bounds_of(depth, T, K)
        if bounds is None:
            raise ValueError(f"frame {frame}: the first frame has no valid depth; cannot start the map")
        f = TriplaneField(*[b.cpu() for b in bounds], self.field_cfg, self.backend, generator=self.gen)
        self.submaps.append(Submap(f.to(self.device), T[:3, 3].cpu().double(), float("inf")))
        self.active = 0

    def bounds_of(self, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor):
        """(lo, hi) (3,) of the points the view observes (20k random pixels) widened by
        ``bounds_margin``; None without valid depth."""
        pts = backproject(depth, K, T, 20000, self.gen)
        if pts.shape[0] == 0:
            return None
        return pts.min(0).values - self.bounds_margin, pts.max(0).values + self.bounds_margin

    def grow(self, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor) -> bool:
        """Grow the active field to the points the view observes (a submap up to ``max_margin``
        beyond its core); True if it grew (its planes are new tensors, on the device)."""
        bounds = self.bounds_of(depth, T, K)
        if bounds is None:
            return False
        lo, hi = (b.cpu().double() for b in bounds)
        s = self.submaps[self.active]
        reach = s.half + self.cfg.max_margin if self.cfg.enabled else None
        grew = s.field.grow(*self.grow_box(s.field, lo, hi, reach, s.centre))
        if grew:
            s.field.to(self.device)
        return grew

    def grow_box(self, field: TriplaneField, lo: torch.Tensor, hi: torch.Tensor, reach: float | None,
                 centre: torch.Tensor):
        """The box to grow ``field`` to for observed bounds [lo, hi] (CPU float64): each side that
        leaves the box goes ``grow_slack`` further, so that the box grows in few, larger steps (each
        growth re-creates the planes and the tracker's CUDA graph); within ``reach`` of ``centre``
        when given."""
        cur_lo, cur_hi = field.box
        lo = torch.where(lo < cur_lo, lo - self.grow_slack, lo)
        hi = torch.where(hi > cur_hi, hi + self.grow_slack, hi)
        if reach is not None:
            lo, hi = torch.maximum(lo, centre - reach), torch.minimum(hi, centre + reach)
        return lo, hi

    def inside_active(self, centres: torch.Tensor) -> list[bool]:
        """Per camera centre (K, 3): whether it lies in the active core widened by ``margin``."""
        s = self.submaps[self.active]
        return ((centres.detach().cpu().double() - s.centre).abs() <= s.half + self.cfg.margin).all(-1).tolist()

    def _activate(self, i: int):
        if self.active >= 0 and self.active != i:
            frozen = self.submaps[self.active].field
            for p in frozen.parameters():
                p.grad = None                                  # no stale gradients kept with it
            self.put_away(self.active)                         # frozen: off the device
        self.active = i
        self.submaps[i].field.to(self.device)

    def update(self, position: torch.Tensor) -> str | None:
        """Apply the switching rule for camera ``position``. Returns None (no change),
        'reactivated' or 'allocated'."""
        if self.submaps[self.active].core_contains(position, self.cfg.hysteresis):
            return None
        for i, s in enumerate(self.submaps):
            if i != self.active and s.core_contains(position):
                self._activate(i)
                return "reactivated"
        self.allocate(position)
        return "allocated"

    def covering(self, points: torch.Tensor) -> list[int]:
        """Indices of submaps whose field box contains any of ``points`` (M, 3)."""
        out = []
        for i, s in enumerate(self.submaps):
            lo, hi = s.lo.to(points.device), s.hi.to(points.device)
            if bool(((points >= lo) & (points <= hi)).all(-1).any()):
                out.append(i)
        return out

    def fused(self, ids: list[int] | None = None) -> FusedField:
        """A :class:`FusedField` over submaps ``ids`` (default: all), moved to the device."""
        ids = list(range(len(self.submaps))) if ids is None else ids
        for i in ids:
            self.submaps[i].field.to(self.device)
        return FusedField([self.submaps[i].field for i in ids], [self.submaps[i].centre for i in ids],
                          self.cfg.idw_power, unseen=self.cfg.unseen_weight)

    def release(self, keep: list[int] | None = None):
        """Put every submap except the active one (and ``keep``) away: back to host memory, or
        with ``spill`` to its file."""
        keep = set(keep or ()) | {self.active}
        for i in range(len(self.submaps)):
            if i not in keep:
                self.put_away(i)

    def put_away(self, i: int) -> None:
        """Submap ``i`` off the device: to host memory, or with ``spill`` to its file."""
        s = self.submaps[i]
        if not self.cfg.spill:
            s.field.to("cpu")
        elif s.in_memory:
            t0 = time.perf_counter()
            s.spill(self._spill_folder() / f"submap-{i:04d}.pt")
            self.spilled, self.spill_s = self.spilled + 1, self.spill_s + time.perf_counter() - t0

    def _spill_folder(self) -> pathlib.Path:
        """This run's own folder under ``spill_dir`` (default: the system's temporary folder),
        removed when the manager is garbage-collected or the interpreter exits; abandoned ones
        beside it (:func:`remove_abandoned_spill`) are removed first."""
        if self.spill_dir is None:
            parent = pathlib.Path(self.cfg.spill_dir or tempfile.gettempdir())
            try:
                parent.mkdir(parents=True, exist_ok=True)
                remove_abandoned_spill(parent)
                folder = pathlib.Path(tempfile.mkdtemp(prefix=SPILL_PREFIX, dir=parent))
                lock = _hold_lock(folder)
            except OSError as e:
                raise OSError(f"submaps.spill_dir: cannot make a folder in {parent} ({e})") from None
            self.spill_dir = folder
            weakref.finalize(self, _remove_spill, folder, lock)
        return self.spill_dir


SPILL_PREFIX = "plgslam-submaps-"         #: spill folders are named this plus a random suffix
_SPILL_LOCK = ".lock"


def _hold_lock(folder: pathlib.Path):
    """Lock ``folder`` for this process (an exclusive flock on ``folder/.lock``, taken before the
    file gets its name, so that no other process sees it unlocked); the open file, or None
    where the system has no flock (such folders are never taken for abandoned)."""
    try:
        import fcntl
    except ImportError:
        return None
    f = open(folder / (_SPILL_LOCK + ".new"), "w")
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    (folder / (_SPILL_LOCK + ".new")).rename(folder / _SPILL_LOCK)
    return f


def _remove_spill(folder: pathlib.Path, lock) -> None:
    shutil.rmtree(folder, ignore_errors=True)
    if lock is not None:
        lock.close()


def remove_abandoned_spill(parent: pathlib.Path) -> list[pathlib.Path]:
    """Remove the spill folders in ``parent`` whose process has ended without removing them
    (killed): their lock can be taken. Returns the folders removed."""
    try:
        import fcntl
    except ImportError:
        return []
    gone = []
    for folder in pathlib.Path(parent).glob(SPILL_PREFIX + "*"):
        try:
            with open(folder / _SPILL_LOCK) as f:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)       # taken: nobody holds it
                shutil.rmtree(folder, ignore_errors=True)
                gone.append(folder)
        except OSError:                    # held by a live run, no lock file (not ours, or too new), gone
            continue
    return gone
