"""A fused surfel model of the tracked frames' depth: the odometry's reference (frame to model).

Each surfel is a world point with a weight and the last frame that saw it. :meth:`SurfelModel.fuse`
projects the model into a tracked frame: surfels within ``band`` (relative) of the observed
depth move to the weighted mean of themselves and the observation, surfels seen in front of the
observed surface (space now seen to be free) lose weight and go at zero, and pixels that no
surfel explains become new surfels. Depth beyond ``max_depth`` is not fused: Kinect-type depth
is noisy and quantised there. :meth:`SurfelModel.render` z-buffers the model into a view
(each surfel covers the 2x2 pixels around its projection) and averages the front surfels'
depths by weight. The model holds at most ``capacity`` surfels: past it, those seen least
recently go first.

Example::

    model = SurfelModel(K, 240, 320)
    model.fuse(depth, grey, T_wc)                # after each tracked frame
    ref_depth, ref_grey = model.render(T_wc)     # (240, 320) each, 0 where the model has nothing
"""
from __future__ import annotations

import torch

from .odometry import vertex_map


class SurfelModel:
    """Args: K (3, 3) intrinsics; height, width: the frames' size; max_depth (m): deeper depth is
    not fused; band: relative depth difference of a match; max_weight: a surfel's weight cap;
    capacity: most surfels kept (default 20 per pixel of a frame)."""

    def __init__(self, K: torch.Tensor, height: int, width: int, max_depth: float = 3.0, band: float = 0.02,
                 max_weight: float = 20.0, capacity: int | None = None):
        self.K = K.float()
        self.h, self.w = int(height), int(width)
        self.max_depth, self.band, self.max_weight = float(max_depth), float(band), float(max_weight)
        self.capacity = int(capacity) if capacity is not None else 20 * self.h * self.w
        dev = K.device
        self.points = torch.zeros(0, 3, device=dev)              #: (M, 3) world points
        self.intensity = torch.zeros(0, device=dev)              #: (M,) grey in [0, 1]
        self.weight = torch.zeros(0, device=dev)                 #: (M,) fused observations, capped
        self.seen = torch.zeros(0, dtype=torch.int64, device=dev)   #: (M,) last frame that matched each
        self.frames = 0                                          #: frames fused so far

    def __len__(self) -> int:
        return self.points.shape[0]

    def state_dict(self) -> dict:
        return {"points": self.points.cpu(), "intensity": self.intensity.cpu(), "weight": self.weight.cpu(),
                "seen": self.seen.cpu(), "frames": self.frames}

    def load_state_dict(self, st: dict) -> None:
        dev = self.K.device
        self.points, self.intensity = st["points"].to(dev), st["intensity"].to(dev)
        self.weight, self.seen = st["weight"].to(dev), st["seen"].to(dev)
        self.frames = int(st["frames"])

    def _project(self, T_wc: torch.Tensor, splat: bool):
        """(z (S,), flat pixel (S,), in front (S,) bool, surfel index (S,)) of the model's
        projections into the view T_wc (4, 4); ``splat``: 4 per surfel (its 2x2 pixels)."""
        R, t = T_wc[:3, :3].float(), T_wc[:3, 3].float()
        pc = (self.points - t) @ R
        z = pc[:, 2]
        zs = z.clamp_min(1e-6)
        u = self.K[0, 0] * pc[:, 0] / zs + self.K[0, 2]
        v = self.K[1, 1] * pc[:, 1] / zs + self.K[1, 2]
        index = torch.arange(len(self), device=z.device)
        if splat:
            u0, v0 = torch.floor(u).long(), torch.floor(v).long()
            u, v = torch.cat([u0, u0 + 1, u0, u0 + 1]), torch.cat([v0, v0, v0 + 1, v0 + 1])
            z, index = z.repeat(4), index.repeat(4)
        else:
            u, v = torch.round(u).long(), torch.round(v).long()
        ok = (z > 0.1) & (u >= 0) & (u < self.w) & (v >= 0) & (v < self.h)
        pix = v.clamp(0, self.h - 1) * self.w + u.clamp(0, self.w - 1)
        zbuf = torch.full((self.h * self.w,), float("inf"), device=z.device)
        zbuf = zbuf.scatter_reduce(0, pix[ok], z[ok], "amin")
        return z, pix, ok & (z <= zbuf[pix] * (1 + self.band)), index

    @torch.no_grad()
    def render(self, T_wc: torch.Tensor):
        """(depth (H, W), intensity (H, W)) of the model seen from T_wc (4, 4): the weighted means
        of the front surfels at each pixel, 0 where none projects."""
        n = self.h * self.w
        if not len(self):
            zero = torch.zeros(self.h, self.w, device=self.K.device)
            return zero, zero.clone()
        z, pix, front, index = self._project(T_wc, splat=True)
        wt = self.weight[index] * front
        sw = torch.zeros(n, device=z.device).scatter_add_(0, pix, wt)
        sums = torch.zeros(2, n, device=z.device).scatter_add_(1, pix.expand(2, -1),
                                                               torch.stack([z, self.intensity[index]]) * wt)
        out = torch.where(sw > 0, sums / sw.clamp_min(1e-12), torch.zeros_like(sums))
        return out[0].view(self.h, self.w), out[1].view(self.h, self.w)

    @torch.no_grad()
    def fuse(self, depth: torch.Tensor, intensity: torch.Tensor, T_wc: torch.Tensor) -> None:
        """Fuse a frame's depth (H, W) metres (0 or non-finite: missing) and intensity (H, W)
        seen from T_wc (4, 4)."""
        D = torch.where(torch.isfinite(depth) & (depth > 0) & (depth < self.max_depth), depth,
                        torch.zeros_like(depth)).float()
        X = vertex_map(D, self.K).reshape(-1, 3) @ T_wc[:3, :3].float().T + T_wc[:3, 3].float()
        D, I = D.reshape(-1), intensity.reshape(-1).float()
        used = torch.zeros(D.shape[0], dtype=torch.bool, device=D.device)
        if len(self):
            z, pix, front, _ = self._project(T_wc, splat=False)
            d = D[pix]
            match = front & (d > 0) & ((z - d).abs() <= self.band * d)
            w0 = self.weight[match, None]
            self.points[match] = (self.points[match] * w0 + X[pix[match]]) / (w0 + 1)
            self.intensity[match] = (self.intensity[match] * w0[:, 0] + I[pix[match]]) / (w0[:, 0] + 1)
            self.weight[match] = (self.weight[match] + 1).clamp(max=self.max_weight)
            self.seen[match] = self.frames
            used[pix[match]] = True
            self.weight[front & (d > 0) & (z < d * (1 - 3 * self.band))] -= 1     # now seen to be free space
            keep = self.weight > 0
            self._select(keep)
        new = (D > 0) & ~used
        count = int(new.sum())
        self.points = torch.cat([self.points, X[new]])
        self.intensity = torch.cat([self.intensity, I[new]])
        self.weight = torch.cat([self.weight, torch.ones(count, device=D.device)])
        self.seen = torch.cat([self.seen, torch.full((count,), self.frames, dtype=torch.int64, device=D.device)])
        self.frames += 1
        if len(self) > self.capacity:
            self._evict(int(0.9 * self.capacity))

    def _evict(self, keep: int) -> None:
        """Keep the ``keep`` surfels seen most recently."""
        self._select(torch.argsort(self.seen, descending=True, stable=True)[:keep])

    def _select(self, which: torch.Tensor) -> None:
        """Keep the surfels ``which`` (a mask or indices) selects."""
        self.points, self.intensity = self.points[which], self.intensity[which]
        self.weight, self.seen = self.weight[which], self.seen[which]
