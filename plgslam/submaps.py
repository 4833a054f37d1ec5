"""Progressive local submaps (PLGSLAM Sec. 3.1) and their inverse-distance-weighted fusion.

Each submap is a :class:`TriplaneField` over its own box: a core cube of edge ``size``
centred on the camera position at its creation, extended by ``margin`` on every side, so
neighbouring submaps overlap. When the tracked camera leaves the active core (by more than
``hysteresis``), the active submap is frozen (moved to host memory, no optimiser state) and
a submap whose core contains the camera is re-activated, or a new one is allocated. With
``spill``, a frozen submap that is not in use lives in a file instead of host memory, and is
read back whenever it is used (fusion, global BA, re-activation, meshing).
"""
from __future__ import annotations

import pathlib
import shutil
import tempfile
import time
import weakref

import torch

from .config import FieldConfig, SubmapConfig
from .field import TriplaneField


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
            return torch.load(self.path, map_location="cpu", weights_only=False)
        except (OSError, RuntimeError) as e:
            raise OSError(f"submaps.spill: cannot read the spilled submap {self.path} ({e})") from None


def _idw_terms(f: TriplaneField, x: torch.Tensor, taper: float, unseen: float):
    """The per-submap factors of the IDW fusion's weight of field ``f`` at ``x`` (N, 3), each (N,):
    the distance to the nearest face of its box (< 0 outside), the taper (0 at a face to 1 at
    ``taper`` metres inside), the trust (``unseen``^2 not observed, ``unseen`` free space, 1 surface
    seen) and the seen weight."""
    to_face = torch.minimum(x - f.lo, f.hi - x).min(-1).values
    seen = f.seen_weight(x.detach()).to(to_face.dtype)
    observed = f.observed_weight(x.detach()).to(to_face.dtype)
    trust = unseen * unseen + (unseen - unseen * unseen) * observed + (1 - unseen) * seen
    return to_face, (to_face / taper).clamp(0, 1), trust, seen


class FusedField(torch.nn.Module):
    """Several submaps seen as one field: at each point the SDF and colour of every submap
    whose box contains it, blended with weights 1 / |x - centre|^p (PLGSLAM's IDW fusion).
    A submap's weight at a point is scaled by its trust there: 1 where it saw a surface near the
    point, ``unseen`` where its rays only crossed the point as free space, ``unseen``^2 where it
    has no observation at all (its features are untrained). So where another submap has seen
    the point the blend is that submap's (``unseen=1``: plain IDW). Exposes the interface of
    :class:`TriplaneField` that rendering and meshing use."""

    def __init__(self, fields: list[TriplaneField], centres: list[torch.Tensor], power: float = 2.0,
                 taper: float = 0.25, unseen: float = 1e-3):
        super().__init__()
        self.taper, self.unseen = taper, unseen
        self.fields = torch.nn.ModuleList(fields)
        self.register_buffer("centres", torch.stack([c.float() for c in centres]))
        self.power = power
        self.backend = fields[0].backend

    @property
    def beta(self):
        return self.fields[0].beta

    @property
    def features(self):
        return self.fields[0].features

    def _weights(self, x):
        """(N, S) normalised weights: 1/d^p, tapered linearly to 0 over the last ``taper`` metres
        inside each box so that the blend has no seam at a box face, times the trust (from
        ``unseen``^2: not observed, over ``unseen``: free space, to 1: surface seen). Continuous in x."""
        w, _ = self._raw_weights(x)
        total = w.sum(-1, keepdim=True)
        return w / total.clamp_min(1e-12), total[:, 0] > 0

    def _raw_weights(self, x):
        """((N, S) unnormalised weights of :meth:`_weights`, (N, S) each submap's seen weight)."""
        d = torch.cdist(x, self.centres.to(x.device)).clamp_min(1e-3)        # (N, S)
        to_face, taper, trust, seen = (torch.stack(t, -1) for t in
                                       zip(*[_idw_terms(f, x, self.taper, self.unseen) for f in self.fields]))
        return torch.where(to_face >= 0, d.pow(-self.power) * taper * trust, torch.zeros_like(d)), seen

    @torch.no_grad()
    def surface_share(self, x):
        """(N,) in [0, 1]: the share of the blend at ``x`` (N, 3) carried by submaps that saw a
        surface there (their seen weight); 0 outside every box. Where it is low, the blend's zero
        level set is no observed surface: free space or the edge of what a submap saw."""
        w, seen = self._raw_weights(x)
        return (w * seen).sum(-1) / w.sum(-1).clamp_min(1e-30)

    def forward(self, x):
        if len(self.fields) == 1:
            return self.fields[0](x)
        w, any_in = self._weights(x)
        outs = [f(x) for f in self.fields]
        sdf = sum(w[:, i] * s for i, (s, _) in enumerate(outs))
        rgb = sum(w[:, i:i + 1] * c for i, (_, c) in enumerate(outs))
        return torch.where(any_in, sdf, torch.ones_like(sdf)), rgb

    def sdf(self, x):
        return self.forward(x)[0]

    def contains(self, x):
        return torch.stack([f.contains(x) for f in self.fields], -1).any(-1)

    @torch.no_grad()
    def is_seen(self, x):
        """(M,) bool: points that some submap has seen (see :meth:`TriplaneField.is_seen`)."""
        return torch.stack([f.is_seen(x) for f in self.fields], -1).any(-1)

    @torch.no_grad()
    def is_observed(self, x):
        """(M,) bool: points that some submap has observed (see :meth:`TriplaneField.is_observed`)."""
        return torch.stack([f.is_observed(x) for f in self.fields], -1).any(-1)


def _per_point(a: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(M,) ``a`` viewed to broadcast over the trailing dimensions of ``like`` (M, ...)."""
    return a.view(-1, *[1] * (like.dim() - 1))


class StreamedBlend:
    """:class:`FusedField`'s blend of submaps ``ids`` of ``manager``, made one submap at a time, for
    meshing: each method takes all its points (M, 3) at once and makes one pass over the submaps,
    reading each (with ``spill``, from its file) and putting it away before the next, so one submap
    is in memory, not all. A submap is evaluated only at the points its weight reaches. Values
    equal FusedField's up to rounding (the weights are normalised after the sum). Results on the CPU."""

    def __init__(self, manager: "SubmapManager", ids: list[int], chunk: int = 65536, taper: float = 0.25):
        self.m, self.ids, self.chunk, self.taper = manager, list(ids), chunk, taper

    def _submaps(self):
        """(field on the device, centre) of each submap in turn, put away after use (not the
        active one)."""
        m = self.m
        for i in self.ids:
            s = m.submaps[i]
            yield s.field.to(m.device), s.centre
            if i != m.active:
                m.put_away(i)

    def _weight(self, f: TriplaneField, centre: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(N,) :class:`FusedField`'s unnormalised weight of field ``f`` at ``x`` (N, 3)."""
        to_face, taper, trust, _ = _idw_terms(f, x, self.taper, self.m.cfg.unseen_weight)
        d = torch.cdist(x, centre.float()[None].to(x.device))[:, 0].clamp_min(1e-3)
        return torch.where(to_face >= 0, d.pow(-self.m.cfg.idw_power) * taper * trust, torch.zeros_like(d))

    def _in_box(self, f: TriplaneField, x: torch.Tensor) -> torch.Tensor:
        """Indices of the points of ``x`` (M, 3) in the box of ``f``, in chunks."""
        return torch.nonzero(((x >= f.lo.cpu()) & (x <= f.hi.cpu())).all(-1))[:, 0].split(self.chunk)

    @torch.no_grad()
    def _blend(self, x: torch.Tensor, value, fill: float, *dims: int) -> torch.Tensor:
        """(M, *dims): sum_i w_i(x) value(f_i, x) / sum_i w_i(x), ``fill`` where no weight reaches x."""
        num, total = torch.zeros(len(x), *dims), torch.zeros(len(x))
        for f, centre in self._submaps():
            for part in self._in_box(f, x):
                xc = x[part].to(self.m.device)
                w = self._weight(f, centre, xc)
                reach = w > 0
                if not bool(reach.any()):
                    continue
                v = value(f, xc[reach])
                num.index_add_(0, part[reach.cpu()], (_per_point(w[reach], v) * v).float().cpu())
                total.index_add_(0, part, w.float().cpu())
        reached = _per_point(total > 0, num).expand_as(num)
        num /= _per_point(total.clamp_min_(1e-30), num)        # in place: these are lattice-sized
        return num.masked_fill_(~reached, fill)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) blended SDF in truncation units, 1 outside every box."""
        return self._blend(x, lambda f, p: f.sdf(p), 1.0)

    def rgb(self, x: torch.Tensor) -> torch.Tensor:
        """(M, 3) blended colour in [0, 1]."""
        return self._blend(x, lambda f, p: f(p)[1], 0.0, 3)

    def surface_share(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) :meth:`FusedField.surface_share`."""
        return self._blend(x, lambda f, p: f.seen_weight(p), 0.0)

    @torch.no_grad()
    def is_observed(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) bool: :meth:`FusedField.is_observed`."""
        out = torch.zeros(len(x), dtype=torch.bool)
        for f, _ in self._submaps():
            for part in self._in_box(f, x):
                out[part] |= f.is_observed(x[part].to(self.m.device)).cpu()
        return out


class SubmapManager:
    """The list of submaps, which one is active, and the switching rule."""

    def __init__(self, cfg: SubmapConfig, field_cfg: FieldConfig, backend: str, device, generator=None):
        self.cfg, self.field_cfg, self.backend = cfg, field_cfg, backend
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
        removed when the manager is garbage-collected or the interpreter exits."""
        if self.spill_dir is None:
            parent = self.cfg.spill_dir or None
            try:
                if parent:
                    pathlib.Path(parent).mkdir(parents=True, exist_ok=True)
                self.spill_dir = pathlib.Path(tempfile.mkdtemp(prefix="plgslam-submaps-", dir=parent))
            except OSError as e:
                raise OSError(f"submaps.spill_dir: cannot make a folder in {parent or tempfile.gettempdir()} ({e})") from None
            weakref.finalize(self, shutil.rmtree, self.spill_dir, ignore_errors=True)
        return self.spill_dir
