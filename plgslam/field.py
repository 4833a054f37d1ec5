"""The local scene representation: multi-level tri-planes + one-blob encoding + two small MLPs.

Geometry:  f_g(gamma(x), T_g(x)) -> (sdf, z)      (sdf in truncation units)
Colour:    f_c(gamma(x), z, T_a(x)) -> rgb in [0, 1]
T_g / T_a are the geometry / appearance tri-plane features (all four levels in one op call),
gamma is the one-blob encoding of x normalised to [0, 1] of the field's encoding box.
"""
from __future__ import annotations

import math
from typing import Protocol

import torch
from torch import nn
from torch.nn import functional as F

from . import ops
from .config import FieldConfig


class Field(Protocol):
    """What rendering, tracking and meshing read of a field: a :class:`TriplaneField`, or several
    submaps fused (:class:`~plgslam.submaps.FusedField`). Points are world coordinates (N, 3)."""

    backend: str                     #: kernel backend of its ops

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(sdf (N,) in truncation units, rgb (N, 3) in [0, 1])."""

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) SDF in truncation units."""

    @property
    def beta(self) -> torch.Tensor:
        """The SDF-to-density sharpness."""

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: inside the field's box."""

    def is_seen(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: near a surface the field has seen."""

    def is_observed(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: observed as surface or as free space."""


def one_blob(u: torch.Tensor, bins: int) -> torch.Tensor:
    """(N, 3) coordinates in [0, 1] -> (N, 3 * bins) Gaussian blobs of width 1/bins."""
    centres = (torch.arange(bins, device=u.device, dtype=u.dtype) + 0.5) / bins
    d = (u.clamp(0, 1)[..., None] - centres) * bins
    return torch.exp(-0.5 * d * d).flatten(-2)


def decode(decoder: nn.Sequential, parts: list[torch.Tensor]) -> torch.Tensor:
    """``decoder`` (from :func:`mlp`) on the concatenation of ``parts`` (N, d_i), without making
    it: the first layer's weight is applied part by part over its columns and the sums added."""
    first, col, h = decoder[0], 0, None
    for x in parts:
        y = F.linear(x, first.weight[:, col:col + x.shape[1]])
        h, col = (y if h is None else h + y), col + x.shape[1]
    return decoder[1:](h + first.bias)


def mlp(inp: int, hidden: int, layers: int, out: int) -> nn.Sequential:
    mods, width = [], inp
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
        width = hidden
    mods.append(nn.Linear(width, out))
    return nn.Sequential(*mods)


def snap_box(lo, hi, step: float) -> tuple[list[int], list[int]]:
    """The box [lo, hi] grown outwards to whole multiples of ``step``, as integer cell indices,
    so that every level's lattice stays aligned when the box grows."""
    lo = torch.floor(torch.as_tensor(lo, dtype=torch.float64) / step + 1e-6).long()
    hi = torch.ceil(torch.as_tensor(hi, dtype=torch.float64) / step - 1e-6).long()
    return lo.tolist(), torch.maximum(hi, lo + 1).tolist()


class TriplaneField(nn.Module):
    """A tri-plane SDF + colour field over the axis-aligned box [lo, hi] (metres).

    Args:
        lo, hi: (3,) box corners; snapped outwards to the coarsest voxel size.
        cfg: :class:`FieldConfig`; backend: kernel backend for the ops.
    """

    def __init__(self, lo, hi, cfg: FieldConfig = FieldConfig(), backend: str = "auto",
                 generator: torch.Generator | None = None):
        super().__init__()
        self.cfg, self.backend = cfg, backend
        self.voxels = tuple(cfg.geo_voxels) + tuple(cfg.app_voxels)
        self.n_geo = len(cfg.geo_voxels)
        self.step = max(self.voxels)
        for v in self.voxels:
            if abs(self.step / v - round(self.step / v)) > 1e-6:
                raise ValueError(f"field voxel sizes must divide the coarsest one ({self.step} m); "
                                 f"{v} m does not (geo_voxels={cfg.geo_voxels}, app_voxels={cfg.app_voxels})")
        self.cells = snap_box(lo, hi, self.step)           # integer box in units of step
        self.register_buffer("offset", torch.zeros(3, dtype=torch.float64))   # the lattice's shift (:meth:`shift`)
        self.register_buffer("lo", torch.zeros(3))
        self.register_buffer("hi", torch.zeros(3))
        self._set_box(self.cells)
        self.register_buffer("enc_lo", self.lo.clone())     # one-blob box: fixed at creation
        self.register_buffer("enc_hi", self.hi.clone())
        self.features = nn.Parameter(self.layout.init_features(cfg.feature_std, generator=generator))
        c = cfg.channels
        blob = 3 * cfg.oneblob_bins if cfg.joint_encoding else 0
        self.geo_decoder = mlp(self.n_geo * c + blob, cfg.hidden, cfg.layers, 1 + cfg.latent)
        n_app = len(cfg.app_voxels)
        self.color_decoder = mlp(blob + cfg.latent + n_app * c, cfg.hidden, cfg.layers, 3)
        self.log_beta = nn.Parameter(torch.tensor(math.log(cfg.beta_init)))
        self.seen_cell = self.step / 2
        self.register_buffer("seen", self._empty_seen())        # cells holding an observed surface
        self.register_buffer("observed", self._empty_seen())    # cells a ray crossed or ended in

    def _empty_seen(self) -> torch.Tensor:
        n = [round((b - a) * self.step / self.seen_cell) for a, b in zip(*self.cells)]
        return torch.zeros(n, dtype=torch.bool, device=self.lo.device)

    def _seen_index(self, x: torch.Tensor):
        idx = torch.floor((x - self.lo) / self.seen_cell).long()
        n = torch.tensor(self.seen.shape, device=x.device)
        ok = ((idx >= 0) & (idx < n)).all(-1)
        return idx.clamp(torch.zeros_like(n), n - 1), ok

    @torch.no_grad()
    def mark_seen(self, x: torch.Tensor, origin: torch.Tensor | None = None) -> None:
        """Record observed surface points (M, 3): the cells (half the coarse voxel) they fall in.
        With the camera ``origin`` (3,), also record the cells on each segment origin -> point as
        observed (free space the rays crossed; the field was trained there)."""
        idx, ok = self._seen_index(x)
        idx = idx[ok]
        self.seen[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        self.observed[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        if origin is None or x.shape[0] == 0:
            return
        o = origin.to(x)
        n = max(1, math.ceil(float((x - o).norm(dim=-1).max()) / (self.seen_cell / 2)))   # samples per segment
        for t in torch.linspace(0, 1, n + 1, device=x.device, dtype=x.dtype)[:-1].split(16):
            idx, ok = self._seen_index((o + t[:, None, None] * (x - o)).reshape(-1, 3))
            idx = idx[ok]
            self.observed[idx[:, 0], idx[:, 1], idx[:, 2]] = True

    def _dilated(self, name: str) -> torch.Tensor:
        """(nx, ny, nz) float: 1 in cells that are set in the bool grid ``name`` ("seen" or
        "observed") or touch one. Kept until the grid is written to or replaced (the fusion asks
        for it per mesh chunk and per tracking iteration); moving the field drops it."""
        grid, cache = getattr(self, name), self.__dict__.setdefault("_dilation", {})
        hit = cache.get(name)
        if hit is None or hit[0] is not grid or hit[1] != grid._version:
            hit = (grid, grid._version, torch.nn.functional.max_pool3d(grid[None, None].float(), 3, 1, 1)[0, 0])
            cache[name] = hit
        return hit[2]

    def _apply(self, fn, *args, **kwargs):
        self.__dict__.pop("_dilation", None)       # no copy left behind on the device a field leaves
        return super()._apply(fn, *args, **kwargs)

    def _lookup(self, grid: str, x: torch.Tensor) -> torch.Tensor:
        """(M,) bool: points in or next to a cell set in the grid named ``grid``."""
        idx, ok = self._seen_index(x)
        return ok & (self._dilated(grid)[idx[:, 0], idx[:, 1], idx[:, 2]] > 0)

    def _interpolate(self, grid: str, x: torch.Tensor) -> torch.Tensor:
        """(M,) in [0, 1]: :meth:`_lookup`'s cells interpolated trilinearly between cell centres
        (continuous in x; 0 outside the box)."""
        u = (2 * (x - self.lo.to(x.dtype)) / (self.hi - self.lo).to(x.dtype) - 1).flip(-1)  # grid_sample's (z, y, x)
        return torch.nn.functional.grid_sample(self._dilated(grid).to(x.dtype)[None, None], u.view(1, -1, 1, 1, 3),
                                               mode="bilinear", padding_mode="zeros", align_corners=False).view(-1)

    @torch.no_grad()
    def is_seen(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) bool: points in a cell (or a neighbour of a cell) that holds an observed surface."""
        return self._lookup("seen", x)

    @torch.no_grad()
    def is_observed(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) bool: points in or next to a cell that a ray of this field's training crossed or ended in."""
        return self._lookup("observed", x)

    @torch.no_grad()
    def seen_weight(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) in [0, 1]: :meth:`is_seen` made continuous in x (0 outside the box)."""
        return self._interpolate("seen", x)

    @torch.no_grad()
    def observed_weight(self, x: torch.Tensor) -> torch.Tensor:
        """(M,) in [0, 1]: :meth:`is_observed` made continuous in x (0 outside the box)."""
        return self._interpolate("observed", x)

    def _set_box(self, cells):
        self.cells = (list(cells[0]), list(cells[1]))
        lo, hi = self._box_of(cells)
        self.lo.copy_(lo)
        self.hi.copy_(hi)
        self.layout = self._layout_of(cells)

    def _box_of(self, cells) -> tuple[torch.Tensor, torch.Tensor]:
        """The corners (3,) (CPU float64) of the integer box ``cells``, on the shifted lattice."""
        off = self.offset.cpu()
        return tuple(torch.tensor(c, dtype=torch.float64) * self.step + off for c in cells)

    @property
    def box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The box corners (3,) exactly (CPU float64; :attr:`lo`, :attr:`hi` are float32)."""
        return self._box_of(self.cells)

    @torch.no_grad()
    def shift(self, d: torch.Tensor) -> None:
        """Move the whole field rigidly by ``d`` (3,) metres (a loop closure moving a frozen submap):
        afterwards it gives at x + d what it gave at x. Its lattice moves with it; a field that
        inherits from it copies texels by index, so it starts off by the shift (under one texel's
        worth of error for shifts below the finest voxel)."""
        d = torch.as_tensor(d, dtype=torch.float64).cpu()
        self.offset += d.to(self.offset.device)
        for name in ("lo", "hi", "enc_lo", "enc_hi"):
            getattr(self, name).add_(d.to(getattr(self, name)))

    @property
    def beta(self) -> torch.Tensor:
        return self.log_beta.exp()

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> plane coordinates in [0, 1]^3 inside the box."""
        return (x - self.lo) / (self.hi - self.lo)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) bool: points inside the box."""
        return ((x >= self.lo) & (x <= self.hi)).all(-1)

    def _encode(self, x):
        feats = ops.triplane_sample(self.normalise(x), self.features, self.layout, backend=self.backend)
        c = self.cfg.channels
        # one split, not two slices: its backward writes the (N, L*C) gradient once, where each
        # slice's would fill a zero tensor of that size and the two be added
        geo, app = feats.split([self.n_geo * c, feats.shape[1] - self.n_geo * c], dim=1)
        if not self.cfg.joint_encoding:
            return geo, app, None
        return geo, app, one_blob((x - self.enc_lo) / (self.enc_hi - self.enc_lo), self.cfg.oneblob_bins)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) world points -> (N,) SDF in truncation units (1 outside the box)."""
        geo, _, blob = self._encode(x)
        s = decode(self.geo_decoder, [geo] if blob is None else [geo, blob])[:, 0]
        return torch.where(self.contains(x), s, torch.ones_like(s))

    def forward(self, x: torch.Tensor):
        """(N, 3) world points -> sdf (N,), rgb (N, 3); outside the box sdf = 1."""
        geo, app, blob = self._encode(x)
        h = decode(self.geo_decoder, [geo] if blob is None else [geo, blob])
        sdf, latent = h.split([1, h.shape[1] - 1], dim=1)
        sdf = sdf[:, 0]
        rgb = torch.sigmoid(decode(self.color_decoder, [latent, app] if blob is None else [blob, latent, app]))
        inside = self.contains(x)
        return torch.where(inside, sdf, torch.ones_like(sdf)), rgb

    @classmethod
    def from_state(cls, cells, state: dict, cfg: FieldConfig, backend: str = "auto") -> "TriplaneField":
        """Rebuild a field saved with ``state_dict()`` whose integer box is ``cells``."""
        f = cls(state["enc_lo"].double(), state["enc_hi"].double(), cfg, backend)   # the creation box
        f._set_box(cells)                                                          # the grown box
        f.features = nn.Parameter(torch.zeros_like(state["features"]))
        f.seen = torch.zeros_like(state["seen"])
        if "observed" not in state:           # a checkpoint from before the observed grid: its surfaces only
            state = {**state, "observed": state["seen"]}
        if "offset" not in state:             # ... from before fields could be shifted
            state = {**state, "offset": torch.zeros(3, dtype=torch.float64)}
        f.observed = torch.zeros_like(state["observed"])
        f.load_state_dict(state)
        return f

    @torch.no_grad()
    def _fresh_features(self, cells) -> torch.Tensor:
        """(num_texels, C) initial features for the box ``cells``, drawn on the CPU from a
        generator seeded by the box. The default generators stay untouched: another thread's
        CUDA-graph capture owns the default CUDA generator, and runs stay reproducible."""
        seed = hash(tuple(tuple(c) for c in cells)) & 0x7FFF_FFFF
        return self.layout.init_features(self.cfg.feature_std, generator=torch.Generator().manual_seed(seed))

    def _layout_of(self, cells) -> ops.PlaneLayout:
        return ops.PlaneLayout.from_box([(b - a) * self.step for a, b in zip(*cells)], self.voxels, self.cfg.channels)

    @torch.no_grad()
    def _place(self, src: torch.Tensor, src_cells, dst: torch.Tensor) -> None:
        """Copy per-texel rows ``src`` (T_src, C) of the box ``src_cells`` into ``dst`` (T, C) of the
        current layout, texel for texel where the two boxes' planes overlap (every box snaps to the
        same world lattice)."""
        src_layout = self._layout_of(src_cells)
        for level, v in enumerate(self.voxels):
            r = round(self.step / v)
            lo_s, lo_d = [c * r for c in src_cells[0]], [c * r for c in self.cells[0]]   # world vertex index
            start = [max(a, b) for a, b in zip(lo_s, lo_d)]
            stop = [min(a + n, b + m) for a, b, n, m in
                    zip(lo_s, lo_d, src_layout.resolutions[level], self.layout.resolutions[level])]
            for p, (a, b) in enumerate(ops.PLANE_AXES):
                if stop[a] <= start[a] or stop[b] <= start[b]:
                    continue                                 # the two boxes' planes do not meet
                part = src_layout.plane(src, level, p)[start[b] - lo_s[b]: stop[b] - lo_s[b],
                                                       start[a] - lo_s[a]: stop[a] - lo_s[a]]
                self.layout.plane(dst, level, p)[start[b] - lo_d[b]: stop[b] - lo_d[b],
                                                 start[a] - lo_d[a]: stop[a] - lo_d[a]] = part

    @torch.no_grad()
    def regrid(self, old: torch.Tensor, old_cells) -> torch.Tensor:
        """A per-texel tensor (T_old, C) of the box ``old_cells`` (before growth) in the current
        layout (T, C): old texels where they moved, zeros on the new ones. For optimiser state."""
        new = old.new_zeros(self.layout.num_texels, old.shape[1])
        self._place(old, old_cells, new)
        return new

    @torch.no_grad()
    def inherit(self, parent: "TriplaneField") -> None:
        """Start from ``parent`` (same config): its decoders, its sharpness and, where the two
        boxes' planes overlap, its features texel for texel (both lattices snap to the same world
        grid). The seen and observed grids stay empty: this field has observed nothing yet."""
        self.geo_decoder.load_state_dict(parent.geo_decoder.state_dict())
        self.color_decoder.load_state_dict(parent.color_decoder.state_dict())
        self.log_beta.copy_(parent.log_beta)
        self._place(parent.features.detach().to(self.features.device), parent.cells, self.features.data)

    @torch.no_grad()
    def grow(self, lo, hi) -> bool:
        """Enlarge the box to cover [lo, hi]; old features are copied texel for texel (the
        lattices align), new texels are initialised like fresh ones. Returns True if it grew."""
        off = self.offset.cpu()
        want_lo, want_hi = snap_box(torch.as_tensor(lo, dtype=torch.float64) - off,
                                    torch.as_tensor(hi, dtype=torch.float64) - off, self.step)
        old_lo, old_hi = self.cells
        new_lo = [min(a, b) for a, b in zip(old_lo, want_lo)]
        new_hi = [max(a, b) for a, b in zip(old_hi, want_hi)]
        if new_lo == old_lo and new_hi == old_hi:
            return False
        old_cells, old = self.cells, self.features.data
        self._set_box((new_lo, new_hi))
        new = self._fresh_features((new_lo, new_hi)).to(device=old.device, dtype=old.dtype)
        self._place(old, old_cells, new)
        self.features = nn.Parameter(new)
        sh = [round((a - b) * self.step / self.seen_cell) for a, b in zip(old_lo, new_lo)]
        for name in ("seen", "observed"):
            old_grid, grid = getattr(self, name), self._empty_seen()
            grid[sh[0]:sh[0] + old_grid.shape[0], sh[1]:sh[1] + old_grid.shape[1], sh[2]:sh[2] + old_grid.shape[2]] = old_grid
            setattr(self, name, grid)
        return True
