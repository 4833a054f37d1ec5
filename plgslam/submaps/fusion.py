"""The inverse-distance-weighted fusion of submaps (PLGSLAM Sec. 3.1): :class:`FusedField` blends
them at once for rendering, :class:`StreamedBlend` one submap at a time for meshing; both weigh a
submap at a point with :func:`idw_weight`."""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from ..field import TriplaneField

if TYPE_CHECKING:
    from .manager import SubmapManager


def idw_weight(f: TriplaneField, centre: torch.Tensor, x: torch.Tensor, power: float, taper: float,
               unseen: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, seen), each (N,): the unnormalised IDW weight of field ``f`` (core centre ``centre``
    (3,)) at ``x`` (N, 3), and its seen weight there. The weight is 1/d^p, 0 outside the box and
    tapered linearly to 0 over the last ``taper`` metres inside it (no seam at a box face), times
    the trust: ``unseen``^2 where ``f`` observed nothing, ``unseen`` where its rays only crossed the
    point as free space, 1 where it saw a surface. Continuous in x."""
    to_face = torch.minimum(x - f.lo, f.hi - x).min(-1).values
    seen = f.seen_weight(x.detach()).to(to_face.dtype)
    observed = f.observed_weight(x.detach()).to(to_face.dtype)
    trust = unseen * unseen + (unseen - unseen * unseen) * observed + (1 - unseen) * seen
    d = torch.cdist(x, centre.float()[None].to(x.device))[:, 0].clamp_min(1e-3)
    w = torch.where(to_face >= 0, d.pow(-power) * (to_face / taper).clamp(0, 1) * trust, torch.zeros_like(d))
    return w, seen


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

    def weights(self, x):
        """((N, S) weights of :func:`idw_weight` normalised over the submaps, (N,) bool: some weight
        reaches the point)."""
        w, _ = self._raw_weights(x)
        total = w.sum(-1, keepdim=True)
        return w / total.clamp_min(1e-12), total[:, 0] > 0

    def _raw_weights(self, x):
        """((N, S) unnormalised weights, (N, S) each submap's seen weight)."""
        w, seen = zip(*[idw_weight(f, c, x, self.power, self.taper, self.unseen)
                        for f, c in zip(self.fields, self.centres)])
        return torch.stack(w, -1), torch.stack(seen, -1)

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
        w, any_in = self.weights(x)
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

    def __init__(self, manager: "SubmapManager", ids: list[int], chunk: int = 65536, taper: float = 0.25,
                 on_submap=None):
        self.m, self.ids, self.chunk, self.taper = manager, list(ids), chunk, taper
        self.on_submap = on_submap      #: called with no argument after each submap of each pass

    def each_submap(self):
        """(field on the device, centre) of each submap in turn, put away after use (not the
        active one)."""
        m = self.m
        for i in self.ids:
            s = m.submaps[i]
            yield s.field.to(m.device), s.centre
            if i != m.active:
                m.put_away(i)
            if self.on_submap is not None:
                self.on_submap()

    def _weight(self, f: TriplaneField, centre: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(N,) :class:`FusedField`'s unnormalised weight of field ``f`` at ``x`` (N, 3)."""
        return idw_weight(f, centre, x, self.m.cfg.idw_power, self.taper, self.m.cfg.unseen_weight)[0]

    def _in_box(self, f: TriplaneField, x: torch.Tensor) -> torch.Tensor:
        """Indices of the points of ``x`` (M, 3) in the box of ``f``, in chunks."""
        return torch.nonzero(((x >= f.lo.cpu()) & (x <= f.hi.cpu())).all(-1))[:, 0].split(self.chunk)

    @torch.no_grad()
    def _blend(self, x: torch.Tensor, value, fill: float, *dims: int) -> torch.Tensor:
        """(M, *dims): sum_i w_i(x) value(f_i, x) / sum_i w_i(x), ``fill`` where no weight reaches x."""
        num, total = torch.zeros(len(x), *dims), torch.zeros(len(x))
        for f, centre in self.each_submap():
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
        for f, _ in self.each_submap():
            for part in self._in_box(f, x):
                out[part] |= f.is_observed(x[part].to(self.m.device)).cpu()
        return out
