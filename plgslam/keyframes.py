"""The global keyframe database: every keyframe of the run, stored compactly.

A keyframe keeps colour as uint8 (3 B/pixel), depth as uint16 millimetres (2 B/pixel) and
its estimated pose T_wc, i.e. 5 * H * W bytes + 64: 1.5 MB at 640x480. Keyframes stay on the
compute device until ``device_budget_bytes`` is used, later ones live in host memory.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .features import SiftFeatures, match_pair, sift_features
from .geometry import invert, transform
from .render import pixel_dirs


@dataclass
class Keyframe:
    frame: int                 #: index of the frame in the sequence
    rgb: torch.Tensor          #: (H, W, 3) uint8
    depth_mm: torch.Tensor     #: (H, W) millimetres as uint16 bits in an int16 tensor
    submap: int = 0            #: the submap that was active when it was taken

    @property
    def nbytes(self) -> int:
        return self.rgb.numel() + 2 * self.depth_mm.numel() + 64


def _encode_depth(depth: torch.Tensor) -> torch.Tensor:
    """Metres -> uint16 millimetres stored as int16 bits (int16 supports every op we need)."""
    mm = torch.round(depth.clamp(0, 65.535) * 1000).to(torch.int32)
    return torch.where(mm > 32767, mm - 65536, mm).to(torch.int16)


def _decode_depth(mm: torch.Tensor) -> torch.Tensor:
    return (mm.to(torch.int32) & 0xFFFF).float() / 1000.0


class KeyframeDatabase:
    """Keyframes with their poses; ``poses`` is an (N, 4, 4) tensor on the compute device."""

    def __init__(self, K: torch.Tensor, height: int, width: int, device, device_budget_bytes: int = 2 << 30):
        self.K, self.height, self.width = K, height, width
        self.device = torch.device(device)
        self.budget = device_budget_bytes
        self.frames: list[Keyframe] = []
        self.poses = torch.zeros(0, 4, 4, device=self.device)
        self.sift: dict[int, object] = {}                  #: keyframe id -> SIFT features
        self.matches: dict[tuple[int, int], object] = {}   #: (kf a, kf b) -> geometrically consistent matches

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def nbytes(self) -> int:
        return sum(k.nbytes for k in self.frames)

    def state_dict(self) -> dict:
        """``{"frames": [(frame, rgb (H, W, 3) uint8, depth_mm (H, W), submap)], "poses": (N, 4, 4),
        "sift": {kf: (uv, desc, depth)}, "matches": {(a, b): tensors or None}}``, tensors on the CPU."""
        return {"frames": [(k.frame, k.rgb.cpu(), k.depth_mm.cpu(), k.submap) for k in self.frames],
                "poses": self.poses.detach().cpu(),
                "sift": {k: tuple(torch.from_numpy(a) for a in (f.uv, f.desc, f.depth)) for k, f in self.sift.items()},
                "matches": dict(self.matches)}

    def load_state_dict(self, st: dict) -> None:
        self.frames = [Keyframe(fr, rgb.to(self.device), d.to(self.device), sub) for fr, rgb, d, sub in st["frames"]]
        self.poses = st["poses"].to(self.device)
        self.sift = {k: SiftFeatures(*(a.numpy() for a in v)) for k, v in st["sift"].items()}
        self.matches = dict(st["matches"])

    def add(self, frame: int, rgb_u8: torch.Tensor, depth: torch.Tensor, T_wc: torch.Tensor, submap: int = 0,
            features: int = 0) -> int:
        """Add a keyframe (rgb (H, W, 3) uint8, depth (H, W) metres, pose T_wc (4, 4)); returns its id.
        ``features`` > 0: also its SIFT features (that many at most), matched with the two before it."""
        on_device = self.device.type == "cpu" or self.nbytes < self.budget
        store = self.device if on_device else torch.device("cpu")
        self.frames.append(Keyframe(frame, rgb_u8.to(store), _encode_depth(depth).to(store), submap))
        self.poses = torch.cat([self.poses, T_wc.detach().to(self.device, torch.float32)[None]])
        kf = len(self.frames) - 1
        if features > 0:
            self.sift[kf] = sift_features(rgb_u8.cpu().numpy(), depth.cpu().numpy(), features)
            self.match([(prev, kf) for prev in range(max(0, kf - 2), kf)])
        return kf

    def match(self, pairs) -> None:
        """SIFT matches of keyframe ``pairs`` [(a, b)] not yet matched, into :attr:`matches`."""
        K = self.K.cpu().double().numpy()
        for a, b in pairs:
            if (a, b) not in self.matches and (b, a) not in self.matches:
                self.matches[(a, b)] = match_pair(self.sift[a], self.sift[b], K)

    def image(self, i: int):
        """(rgb float (H, W, 3) in [0, 1], depth float (H, W) metres) of keyframe i on the device."""
        kf = self.frames[i]
        return kf.rgb.to(self.device).float() / 255.0, _decode_depth(kf.depth_mm.to(self.device))

    def batch(self, ids: list[int], extra: list[tuple[torch.Tensor, torch.Tensor]] = ()) -> "FrameBatch":
        """Keyframes ``ids`` (then the ``extra`` (rgb, depth) frames) stacked on the device."""
        frames = [self.image(i) for i in ids] + list(extra)
        return FrameBatch(torch.stack([f[0] for f in frames]), torch.stack([f[1] for f in frames]))

    def sample(self, ids: list[int], n: int, generator: torch.Generator, border: int = 0):
        """``n`` random pixels spread evenly over keyframes ``ids``: see :meth:`FrameBatch.sample`."""
        return self.batch(ids).sample(n, generator, border)

    def overlap(self, points_w: torch.Tensor, ids=None) -> torch.Tensor:
        """Fraction of world points (M, 3) that project inside each keyframe (len(ids),)."""
        ids = list(range(len(self))) if ids is None else list(ids)
        if not ids:
            return torch.zeros(0)
        T_cw = invert(self.poses[ids])                                 # (N, 4, 4)
        pc = transform(T_cw[:, None], points_w[None].expand(len(ids), -1, -1))   # (N, M, 3)
        z = pc[..., 2]
        u = self.K[0, 0] * pc[..., 0] / z.clamp_min(1e-6) + self.K[0, 2]
        v = self.K[1, 1] * pc[..., 1] / z.clamp_min(1e-6) + self.K[1, 2]
        inside = (z > 0.05) & (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)
        return inside.float().mean(-1)


@dataclass
class FrameBatch:
    """S frames stacked on one device, for ray sampling and warping without host round trips."""
    rgb: torch.Tensor          #: (S, H, W, 3) float in [0, 1]
    depth: torch.Tensor        #: (S, H, W) metres, 0 = missing

    def __len__(self) -> int:
        return self.rgb.shape[0]

    def slot_starts(self, n: int) -> list[int]:
        """Where each slot's rays begin among ``n`` sampled rays (S + 1 values, last = n)."""
        s = len(self)
        return [-(-j * n // s) for j in range(s + 1)]

    def sample(self, n: int, generator: torch.Generator, border: int = 0, repeats: int = 1):
        """``n`` random pixels, slot j owning rays ``slot_starts(n)[j]`` to ``[j + 1]`` (counts differ
        by at most one), ``repeats`` times over, one block after the other; ``generator`` lives on
        the batch's device. Returns (which (m,) slot, uv (m, 2), rgb (m, 3), depth (m,)), m = repeats n."""
        s, h, w = self.depth.shape
        dev = self.depth.device
        which = (torch.arange(n, device=dev) * s // n).repeat(repeats)
        ys = torch.randint(border, h - border, (repeats * n,), generator=generator, device=dev)
        xs = torch.randint(border, w - border, (repeats * n,), generator=generator, device=dev)
        return which, torch.stack([xs, ys], -1).float(), self.rgb[which, ys, xs], self.depth[which, ys, xs]


def backproject(depth: torch.Tensor, K: torch.Tensor, T_wc: torch.Tensor, n: int, generator) -> torch.Tensor:
    """Up to ``n`` random valid-depth pixels of a (H, W) depth image as (m, 3) world points."""
    ys, xs = torch.nonzero(depth > 0, as_tuple=True)
    if ys.numel() == 0:
        return depth.new_zeros(0, 3)
    pick = torch.randint(0, ys.numel(), (min(n, ys.numel()),), generator=generator).to(ys.device)
    ys, xs = ys[pick], xs[pick]
    uv = torch.stack([xs, ys], -1).float()
    pc = pixel_dirs(uv, K) * depth[ys, xs][:, None]
    return transform(T_wc, pc)
