"""A submap's storage: its field in memory, or spilled to a file and read back on first use."""
from __future__ import annotations

import pathlib
import pickle
import time

import torch

from ..field import TriplaneField


class Submap:
    """A submap: its field, its core centre (3,) (CPU, float64) and the half edge of its core.
    :meth:`spill` moves the field to a file; :attr:`field` reads it back on first use."""

    def __init__(self, field: TriplaneField, centre: torch.Tensor, half: float):
        self._field: TriplaneField | None = field
        self.centre, self.half = centre, half
        self.path: pathlib.Path | None = None      #: the spill file, once written
        self._box: tuple | None = None             #: the box (lo, hi) while spilled
        self._rebuild = (field.cfg, field.backend)
        self.reads, self.read_s = 0, 0.0            #: times the field was read back, seconds it took

    def core_contains(self, p: torch.Tensor, slack: float = 0.0) -> bool:
        return bool(((p.cpu().double() - self.centre).abs() <= self.half + slack).all())

    @property
    def in_memory(self) -> bool:
        return self._field is not None

    @property
    def field(self) -> TriplaneField:
        """The field, read back from its spill file (on the CPU) if it is not in memory."""
        if self._field is None:
            t0 = time.perf_counter()
            with torch.random.fork_rng(devices=[]):          # building the field draws; the run's RNG stays
                saved = self._read()
                self._field = TriplaneField.from_state(saved["cells"], saved["state"], *self._rebuild)
            self.reads, self.read_s = self.reads + 1, self.read_s + time.perf_counter() - t0
        return self._field

    @property
    def lo(self) -> torch.Tensor:
        """(3,) CPU float32 corner of the field box (known without reading a spilled field)."""
        return self._field.lo.detach().cpu() if self._field is not None else self._box[0]

    @property
    def hi(self) -> torch.Tensor:
        return self._field.hi.detach().cpu() if self._field is not None else self._box[1]

    def saved_state(self) -> dict:
        """{"cells", "state"}: the field's integer box and CPU state dict (from the file if spilled)."""
        if self._field is None:
            return self._read()
        return {"cells": self._field.cells, "state": {k: v.detach().cpu() for k, v in self._field.state_dict().items()}}

    def spill(self, path: pathlib.Path) -> None:
        """Write the field to ``path`` (atomically) and drop it from memory; a no-op if it is not in memory."""
        if self._field is None:
            return
        tmp = path.with_suffix(".tmp")
        try:
            torch.save(self.saved_state(), tmp)
            tmp.replace(path)
        except OSError as e:
            raise OSError(f"submaps.spill: cannot write {path} ({e}); set submaps.spill_dir to a "
                          f"writable folder with room, or submaps.spill=false") from None
        self._box = (self.lo, self.hi)
        self._field, self.path = None, path

    def _read(self) -> dict:
        try:
            return torch.load(self.path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, pickle.UnpicklingError) as e:
            raise OSError(f"submaps.spill: cannot read the spilled submap {self.path} ({e})") from None

