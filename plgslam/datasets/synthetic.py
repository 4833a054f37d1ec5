"""Procedural indoor scene with exact ground truth, rendered by analytic ray casting.

Four rooms (each 3.0-3.6 m square, 2.5 m high) in a 2 x 2 grid, joined by four door openings
(0.9 x 2.1 m), with floor, ceiling, walls and box furniture. Everything is an axis-aligned box
(world frame: z up, metres, floor at z = 0), so depth is exact: a ray's hit is the nearest
entry into a solid box or its exit from the building's shell. Colour is a view-independent
procedural albedo (tiles, stripes, sums of 3D sinusoids, per-room colours) times a fixed
per-face-orientation shading, so the same surface point has the same colour in every frame.

The camera (OpenCV axes, T_wc) follows a smooth closed tour A -> B -> C -> D -> A through
the rooms' centres and doors, at ``speed`` metres per frame (default 2.5 cm) with gentle
look-around, pitch, roll and height changes (< 2 degrees per frame). Frame 0 is in room A
about 0.9 m before the door to room B; the full tour is ``frames_per_tour`` frames (about 500
at the default speed), after which the path repeats (loop closure). ``speed=None`` instead
fits exactly one tour into ``n_frames``.

Long sequences: past ``frames_per_tour`` the camera goes round again, so ``n_frames=1500``
(about three tours) leaves and re-enters each of the four rooms three times, along the same
path each time.

``layout="six_rooms"`` and ``"eight_rooms"`` widen the building to two rows of 3 or 4 rooms
(9.0-10.8 or 12.0-14.4 m long): doors join neighbours within a row, and the end columns' rooms
across the rows, so the tour goes out along one row and back along the other (about 710 or 970
frames a round; the look-around keeps about its rate per metre). A middle room has its cabinet beside
the door in its lower-x wall.

``layout="single_room"`` instead renders one closed room (4.2-4.8 m square, no doors) with a
piece of furniture against each wall and tall blocks in two opposite corners; the camera
circles its centre on an ellipse (about 6 m round, 240 frames at the default speed) looking
ahead and about 30 degrees outwards, so that it sweeps the walls and furniture. Frame 0 is
on the ellipse's +x end.
"""
from __future__ import annotations

import numpy as np

from .base import Intrinsics, RGBDDataset

__all__ = ["LAYOUTS", "SyntheticScene"]

LAYOUTS = ("four_rooms", "six_rooms", "eight_rooms", "single_room")
COLUMNS = {"four_rooms": 2, "six_rooms": 3, "eight_rooms": 4}  #: the multi-room layouts: 2 rows of this many rooms

HEIGHT, WALL, DOOR_W, DOOR_H = 2.5, 0.12, 0.9, 2.1
FLOOR, CEILING, WALLS, FURNITURE = 0, 1, 2, 3
_SHADE = np.array([[0.80, 0.92], [0.72, 0.86], [0.70, 1.0]])  # [axis, normal>0]


class SyntheticScene(RGBDDataset):
    """Procedural multi-room (or 1-room) RGB-D sequence (``name='synthetic'``, exact GT poses, depth and mesh).

    Args:
        seed: layout, furniture, colours and textures.
        layout: 'four_rooms' (the tour through four rooms), 'six_rooms' or 'eight_rooms' (two rows of 3 or 4
            rooms), or 'single_room' (one room, a loop inside it).
        width, height: image size (intrinsics fx = fy = 0.75 * width, centred principal point).
        n_frames: raw frame count (before ``stride``/``start``/``end``).
        speed: metres per frame along the tour, or None to fit one tour into ``n_frames``.
        depth_noise: std (m) of Gaussian depth noise (seeded per frame), 0 = exact.
        cache_frames: rendered frames kept in memory (LRU).
        **options: RGBDDataset options (stride, start, end, resize, crop_edge, max_depth, ...).
    """
    name = "synthetic"
    depth_scale = 1.0

    def __init__(self, seed=0, width=160, height=120, n_frames=100, *, layout="four_rooms", speed=0.025,
                 depth_noise=0.0, cache_frames=256, **options):
        super().__init__(**options)
        if int(n_frames) < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.layout = layout
        self._columns = COLUMNS.get(layout, 1)
        self.seed, self.depth_noise, self._cache_max = int(seed), float(depth_noise), int(cache_frames)
        self._cache: dict[int, tuple] = {}
        rng = np.random.default_rng(self.seed)
        if layout in COLUMNS:
            self._build_layout(rng)
            self._build_texture(rng)
            self._build_path(rng)
        else:
            self._build_single_room(rng)
            self._build_texture(rng)
            self._build_room_path(rng)
        n = int(n_frames)
        self.speed = self.tour_length / n if speed is None else float(speed)
        self.frames_per_tour = self.tour_length / self.speed
        s = (self._s0 + self.speed * np.arange(n)) % self.tour_length
        poses = np.stack([self._pose_at(v) for v in s])
        f = 0.75 * width
        self._setup(np.arange(n) / 30.0, poses, Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height))

    # ------------------------------------------------------------------ layout
    def _build_layout(self, rng):
        n = self._columns
        wx, wy = rng.uniform(3.0, 3.6, n), rng.uniform(3.0, 3.6, 2)
        X, Y, t = wx.sum(), wy.sum(), WALL / 2
        self.room_x, self.room_y = wx, wy
        self._shell = (np.zeros(3), np.array([X, Y, HEIGHT]))
        xs = np.cumsum(wx)
        self._x_walls = xs[:-1]    # x of the walls between columns
        self._col_c = xs - wx / 2  # room centres (x of column, y of row)
        self._row_c = np.array([wy[0] / 2, wy[0] + wy[1] / 2])
        boxes, kinds = [], []

        def add(lo, hi, kind=WALLS):
            boxes.append((np.array(lo, float), np.array(hi, float)))
            kinds.append(kind)

        # walls at x = xs[k] (a door in each row) and at y = wy0 (doors in the end columns); spans as (a, b).
        y0, d = wy[0], DOOR_W / 2
        for x0 in self._x_walls:
            for a, b in self._spans(0, Y, self._row_c, []):
                add((x0 - t, a, 0), (x0 + t, b, HEIGHT))
            for c in self._row_c:
                add((x0 - t, c - d, DOOR_H), (x0 + t, c + d, HEIGHT))
        ends = self._col_c[[0, -1]]
        for a, b in self._spans(0, X, ends, [(x0 - t, x0 + t) for x0 in self._x_walls]):
            add((a, y0 - t, 0), (b, y0 + t, HEIGHT))
        for c in ends:
            add((c - d, y0 - t, DOOR_H), (c + d, y0 + t, HEIGHT))
        for i in range(n):
            for j in range(2):
                for lo, hi in self._furniture(rng, i, j):
                    add(lo, hi, FURNITURE)
        self.box_lo = np.stack([b[0] for b in boxes])
        self.box_hi = np.stack([b[1] for b in boxes])
        self.box_kind = np.array(kinds)

    def _build_single_room(self, rng):
        """One closed room [0, X] x [0, Y]: the shell's walls plus furniture boxes."""
        X, Y = rng.uniform(4.2, 4.8, 2)
        self.room_x, self.room_y = np.array([X]), np.array([Y])
        self._shell = (np.zeros(3), np.array([X, Y, HEIGHT]))
        self._col_c, self._row_c = np.array([X / 2]), np.array([Y / 2])
        boxes = self._room_furniture(rng, X, Y)
        self.box_lo = np.stack([b[0] for b in boxes])
        self.box_hi = np.stack([b[1] for b in boxes])
        self.box_kind = np.full(len(boxes), FURNITURE)

    @staticmethod
    def _room_furniture(rng, X, Y):
        """(lo, hi) boxes of a room [0, X] x [0, Y]: one piece against the middle of each wall
        (a tall cabinet, a table with a box on it, a low sideboard, a shallow shelf), each more
        than 1 m from the corners so that none touches another, and a tall block in the
        corners (0, 0) and (X, Y)."""
        def against(wall, dep, ln, h):
            """Box of depth ``dep``, length ``ln`` and height ``h`` against ``wall`` (axis, at 0 or far side)."""
            axis, far = wall
            L = (Y, X)[axis]                                 # the wall x = . runs along y and vice versa
            c = L * rng.uniform(0.4, 0.6)
            lo, hi = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, h])
            side = (X, Y)[axis]
            lo[axis], hi[axis] = (side - dep, side) if far else (0.0, dep)
            lo[1 - axis], hi[1 - axis] = c - ln / 2, c + ln / 2
            return lo, hi

        out = [against((0, False), rng.uniform(0.35, 0.6), rng.uniform(0.8, 1.2), rng.uniform(1.2, 1.9)),
               against((1, False), rng.uniform(0.5, 0.8), rng.uniform(0.9, 1.2), rng.uniform(0.45, 0.8))]
        (tx0, ty0, _), (tx1, ty1, th) = out[1]
        s, hs = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.35)
        px, py = (tx0 + tx1) / 2 + rng.uniform(-0.2, 0.2), (ty0 + ty1) / 2
        out.append((np.array([px - s / 2, py - s / 2, th]), np.array([px + s / 2, py + s / 2, th + hs])))
        out += [against((0, True), rng.uniform(0.4, 0.6), rng.uniform(0.8, 1.2), rng.uniform(0.5, 1.0)),
                against((1, True), rng.uniform(0.3, 0.45), rng.uniform(0.8, 1.2), rng.uniform(1.4, 2.0))]
        s, t = rng.uniform(0.35, 0.55, 2)
        out += [(np.zeros(3), np.array([s, s, rng.uniform(1.0, 2.0)])),
                (np.array([X - t, Y - t, 0.0]), np.array([X, Y, rng.uniform(1.0, 2.0)]))]
        return out

    @staticmethod
    def _spans(a, b, doors, gaps):
        """Wall intervals of [a, b] minus door openings (centres ``doors``) and ``gaps``."""
        cuts = sorted([(c - DOOR_W / 2, c + DOOR_W / 2) for c in doors] + list(gaps))
        out, cur = [], a
        for lo, hi in cuts:
            if lo > cur:
                out.append((cur, lo))
            cur = max(cur, hi)
        return out + ([(cur, b)] if cur < b else [])

    def _furniture(self, rng, i, j):
        """Boxes along room (i, j)'s outer y-wall and an x-wall (the outer one in an end column, else
        the one at its lower x, beside its door) plus a corner block and a box on a table."""
        (x0, x1), (y0, y1) = self._room_rect(i, j)
        last, middle = i == self._columns - 1, 0 < i < self._columns - 1
        sx, sy = (1, -1)[last], (1, -1)[j]  # direction away from the outer walls
        ox, oy = (x0, x1)[last], (y0, y1)[j]  # outer wall coordinates
        if middle:                          # the x-wall at x0 is inner, with a door
            ox += WALL / 2
        ix, iy = (x1, x0)[last] - sx * WALL / 2, (y1, y0)[j] - sy * WALL / 2  # inner wall faces
        cx, cy = self._col_c[i], self._row_c[j]

        def block(ax, ay, bx, by, z0, z1):
            return (np.array([min(ax, bx), min(ay, by), z0]), np.array([max(ax, bx), max(ay, by), z1]))

        out = []
        # cabinet / shelf against that x-wall, in the half of the room near the inner y-wall (past its door)
        dep, ln, h = rng.uniform(0.35, 0.6), rng.uniform(0.7, 1.2), rng.uniform(0.8, 1.9)
        door = DOOR_W / 2 if middle else 0.0
        ln = min(ln, abs(iy - cy) - door - 0.2) if middle else ln
        lo, hi = min(cy, iy) + ln / 2 + 0.1, max(cy, iy) - ln / 2 - 0.1
        lo, hi = (lo + door, hi) if iy > cy else (lo, hi - door)
        yc = rng.uniform(lo, hi) if hi > lo else (cy + iy) / 2
        out.append(block(ox, yc - ln / 2, ox + sx * dep, yc + ln / 2, 0.0, h))
        # table / bed against the outer y-wall, near the other x-wall, with a box on top
        dep, ln, h = rng.uniform(0.5, 0.8), rng.uniform(0.9, 1.4), rng.uniform(0.45, 0.8)
        xc = (cx + ix) / 2 + rng.uniform(-0.2, 0.2)
        xc -= sx * max(0.0, sx * (xc + sx * ln / 2 - ix))  # not into that wall
        out.append(block(xc - ln / 2, oy, xc + ln / 2, oy + sy * dep, 0.0, h))
        s, hs = rng.uniform(0.2, 0.35), rng.uniform(0.15, 0.35)
        px, py = xc + rng.uniform(-0.2, 0.2), oy + sy * dep / 2
        out.append(block(px - s / 2, py - s / 2, px + s / 2, py + s / 2, h, h + hs))
        # tall block in the corner of that x-wall and the outer y-wall
        s, h = rng.uniform(0.35, 0.55), rng.uniform(1.0, 2.0)
        out.append(block(ox, oy, ox + sx * s, oy + sy * s, 0.0, h))
        return out

    def _room_rect(self, i, j):
        xs, ys = [0.0, *self._x_walls, self.room_x.sum()], [0, self.room_y[0], self.room_y.sum()]
        return (xs[i], xs[i + 1]), (ys[j], ys[j + 1])

    # ------------------------------------------------------------------ appearance
    def _build_texture(self, rng):
        k = 12
        dirs = rng.normal(size=(k, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        freq = np.exp(rng.uniform(np.log(4.0), np.log(40.0), k))  # wavelengths 0.16 - 1.6 m
        self._waves = dirs * freq[:, None]
        self._phase = rng.uniform(0, 2 * np.pi, k)
        self._amp = 1.0 / np.sqrt(freq) / np.sum(1.0 / np.sqrt(freq)) * 2.0
        hue = rng.uniform(0, 1, max(4, 2 * self._columns))
        self._room_wall = np.stack([_hsv(h, 0.25, 0.9) for h in hue])
        self._room_floor = np.stack([_hsv(h, 0.45, 0.65) for h in (hue + 0.5) % 1])
        nf = int((self.box_kind == FURNITURE).sum())
        self._box_color = np.ones((len(self.box_kind), 3))
        self._box_color[self.box_kind == FURNITURE] = np.stack(
            [_hsv(h, rng.uniform(0.4, 0.8), rng.uniform(0.55, 0.95)) for h in rng.uniform(0, 1, nf)])

    def _noise(self, p):
        """Smooth band-limited noise in about [-1, 1] at points p (M, 3)."""
        return np.sin(p @ self._waves.T.astype(np.float32) + self._phase.astype(np.float32)) @ self._amp.astype(np.float32)

    def room_of(self, p):
        if self.layout == "single_room":
            return np.zeros(len(p), int)
        column = np.searchsorted(self._x_walls, p[:, 0])
        return column + self._columns * (p[:, 1] > self.room_y[0]).astype(int)

    def shade(self, p, axis, sign, box):
        """Colour in [0, 1] (M, 3) of surface points p (M, 3) with normal ``sign * e_axis``;
        ``box`` is the solid's index or -1 for the shell (floor, ceiling, outer walls)."""
        p = np.asarray(p, np.float32)
        kind = np.where(box >= 0, self.box_kind[np.maximum(box, 0)], WALLS)
        kind[(box < 0) & (axis == 2)] = np.where(sign[(box < 0) & (axis == 2)] > 0, FLOOR, CEILING)
        out = np.empty((len(p), 3), np.float32)
        for k, fn in ((FLOOR, self._floor), (CEILING, self._ceiling), (WALLS, self._wall), (FURNITURE, self._furn)):
            m = np.flatnonzero(kind == k)
            if m.size:
                out[m] = fn(p[m], axis[m], sign[m], box[m])
        return np.clip(out * _SHADE[axis, (sign > 0).astype(int)][:, None], 0, 1)

    def _room_facing(self, p, axis, sign):
        q = p.copy()
        q[np.arange(len(p)), axis] += 0.05 * sign
        return self.room_of(q)

    def _wall(self, p, axis, sign, box):
        u = np.where(axis == 0, p[:, 1], p[:, 0])  # horizontal coordinate along the wall
        stripe = 0.5 + 0.5 * np.sin(2 * np.pi * u / 0.35 + 3 * np.sin(2 * np.pi * p[:, 2] / 1.3))
        band = (np.abs(p[:, 2] - 1.0) < 0.04) | (p[:, 2] < 0.1)
        g = 0.72 + 0.1 * self._noise(p) + 0.18 * stripe - 0.3 * band
        return self._room_wall[self._room_facing(p, axis, sign)] * g[:, None]

    def _floor(self, p, axis, sign, box):
        tile = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 1] / 0.5)) % 2
        grout = np.minimum(p[:, 0] % 0.5, p[:, 1] % 0.5) < 0.025
        g = 0.7 + 0.2 * tile + 0.1 * self._noise(p) - 0.35 * grout
        return self._room_floor[self._room_facing(p, axis, sign)] * g[:, None]

    def _ceiling(self, p, axis, sign, box):
        return np.repeat((0.81 + 0.07 * self._noise(p))[:, None], 3, 1)

    def _furn(self, p, axis, sign, box):
        grain = 0.5 + 0.5 * np.sin(2 * np.pi * (p[:, 2] + 0.3 * p[:, 0] + 0.2 * p[:, 1]) / 0.09)
        return self._box_color[box] * (0.7 + 0.15 * self._noise(p) + 0.15 * grain)[:, None]

    # ------------------------------------------------------------------ camera path
    def _build_path(self, rng, step=0.01, sigma=0.75):
        cx, cy = self._col_c, self._row_c
        xs, y0 = self._x_walls, self.room_y[0]
        row = [cx[0]]                                   # x of the room centres and the doors between them
        for x, c in zip(xs, cx[1:]):
            row += [x, c]
        way = np.array([[x, cy[0]] for x in row] + [[cx[-1], y0]] + [[x, cy[1]] for x in row[::-1]] + [[cx[0], y0]])
        pts = _resample(np.vstack([way, way[:1]]), step)[:-1]
        pts = _circular_smooth(pts, sigma / step)
        self._set_loop(pts, step)
        self._phases = rng.uniform(0, 2 * np.pi, 4)
        self._wiggles = tuple(k * self._columns // 2 for k in (5, 3, 4, 6))  # the same per metre of tour
        start = np.array([xs[0] - 0.9, cy[0]])
        self._s0 = float(np.argmin(np.linalg.norm(self._path - start, axis=1)) * step)

    def _build_room_path(self, rng, step=0.01, clearance=1.25, outwards=0.5):
        """Anticlockwise ellipse about the room's centre, ``clearance`` m inside the walls;
        the view turns ``outwards`` rad from the direction of travel towards the walls."""
        X, Y = self.room_x[0], self.room_y[0]
        a = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
        ellipse = np.stack([X / 2 + (X / 2 - clearance) * np.cos(a), Y / 2 + (Y / 2 - clearance) * np.sin(a)], 1)
        self._set_loop(ellipse, step)
        self._yaw = self._yaw - outwards
        self._phases = rng.uniform(0, 2 * np.pi, 4)
        self._wiggles = (2, 1, 2, 3)
        self._s0 = 0.0

    def _set_loop(self, pts, step):
        """Closed camera path through points (P, 2): resampled every ``step`` m, yaw along it."""
        pts = _resample(np.vstack([pts, pts[:1]]), step)[:-1]
        self._path, self._path_step = pts, step
        self.tour_length = len(pts) * step
        tang = np.roll(pts, -1, 0) - np.roll(pts, 1, 0)
        yaw = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
        turns = (yaw[-1] - yaw[0]) + (np.arctan2(np.sin(yaw[0] - yaw[-1]), np.cos(yaw[0] - yaw[-1])))
        ramp = turns * np.arange(len(yaw)) / len(yaw)
        self._yaw = _circular_smooth((yaw - ramp)[:, None], 0.6 / step)[:, 0] + ramp

    def _pose_at(self, s) -> np.ndarray:
        """T_wc (4, 4) at arc length s (m) along the tour."""
        L, ph, (ky, kp, kr, kz) = self.tour_length, self._phases, self._wiggles
        k = s / self._path_step
        i0 = int(np.floor(k)) % len(self._path)
        i1, w = (i0 + 1) % len(self._path), k - np.floor(k)
        xy = (1 - w) * self._path[i0] + w * self._path[i1]
        dyaw = np.angle(np.exp(1j * (self._yaw[i1] - self._yaw[i0])))
        a = 2 * np.pi * s / L
        yaw = self._yaw[i0] + w * dyaw + 0.18 * np.sin(ky * a + ph[0])
        pitch = -0.18 + 0.08 * np.sin(kp * a + ph[1])
        roll = 0.03 * np.sin(kr * a + ph[2])
        z = 1.4 + 0.06 * np.sin(kz * a + ph[3])
        f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
        right = np.cross(f, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(f, right)
        c, sn = np.cos(roll), np.sin(roll)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = c * right + sn * down, -sn * right + c * down, f
        T[:3, 3] = [xy[0], xy[1], z]
        return T

    # ------------------------------------------------------------------ rendering
    def cast(self, origin, dirs):
        """Ray cast from ``origin`` (3,) along ``dirs`` (M, 3) (any length).

        Returns t (M,) (hit = origin + t * dirs), axis (M,) int and sign (M,) of the surface
        normal ``sign * e_axis`` (facing the ray), and box (M,) solid index or -1 for the shell.
        Slab tests in float32, one box at a time (boxes entirely behind the rays are skipped).
        """
        d = np.asarray(dirs, np.float32)
        d = np.where(np.abs(d) < 1e-12, np.copysign(np.float32(1e-12), d), d)
        inv = np.ascontiguousarray((1.0 / d).T)  # (3, M)
        o = np.asarray(origin, np.float32)
        slo, shi = (x.astype(np.float32) for x in self._shell)
        tfar = np.maximum((slo[:, None] - o[:, None]) * inv, (shi[:, None] - o[:, None]) * inv)
        axis = tfar.argmin(0)
        t = tfar[axis, np.arange(len(d))]
        box = np.full(len(d), -1)
        for b in self._boxes_ahead(origin, d):
            near, far = [], []
            for k in range(3):
                p, q = (self.box_lo[b, k] - o[k]) * inv[k], (self.box_hi[b, k] - o[k]) * inv[k]
                near.append(np.minimum(p, q))
                far.append(np.maximum(p, q))
            tn = np.maximum(np.maximum(near[0], near[1]), near[2])
            tf = np.minimum(np.minimum(far[0], far[1]), far[2])
            idx = np.flatnonzero((tn <= tf) & (tn > 1e-6) & (tn < t))
            if idx.size:
                t[idx], box[idx] = tn[idx], b
                n0, n1, n2 = near[0][idx], near[1][idx], near[2][idx]
                axis[idx] = np.where((n0 >= n1) & (n0 >= n2), 0, np.where(n1 >= n2, 1, 2))
        sign = -np.sign(d[np.arange(len(d)), axis])
        return t.astype(np.float64), axis, sign, box

    def _boxes_ahead(self, origin, dirs):
        """Indices of solids with a corner in front of the camera (cheap conservative cull)."""
        mean = dirs.mean(0)
        cos_half = np.min(dirs @ mean / np.linalg.norm(dirs, axis=1)) / np.linalg.norm(mean)
        corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
        pts = np.where(corners[None], self.box_hi[:, None], self.box_lo[:, None]) - origin  # (B, 8, 3)
        ahead = pts @ (mean / np.linalg.norm(mean)) > -1e-6
        return np.flatnonzero(ahead.any(1)) if cos_half > 0 else np.arange(len(self.box_lo))

    def render(self, T_wc, intrinsics: Intrinsics | None = None):
        """Render (rgb (H, W, 3) uint8, depth (H, W) float32 z-depth in m) at any pose."""
        K = intrinsics or self.native_intrinsics
        u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
        rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], -1).reshape(-1, 3)
        R, o = np.asarray(T_wc)[:3, :3], np.asarray(T_wc)[:3, 3]
        dirs = rays @ R.T
        t, axis, sign, box = self.cast(o, dirs)
        rgb = self.shade(o + t[:, None] * dirs, axis, sign, box)
        rgb = (rgb * 255 + 0.5).astype(np.uint8).reshape(K.height, K.width, 3)
        return rgb, t.astype(np.float32).reshape(K.height, K.width)  # z of rays is 1 -> t = depth

    def _read(self, k: int):
        if k in self._cache:
            rgb, depth = self._cache.pop(k)
        else:
            rgb, depth = self.render(self._poses[k])
            if self.depth_noise > 0:
                rng = np.random.default_rng([self.seed, k])
                depth = np.maximum(depth + rng.normal(0, self.depth_noise, depth.shape).astype(np.float32), 0)
        self._cache[k] = (rgb, depth)
        if len(self._cache) > self._cache_max:
            self._cache.pop(next(iter(self._cache)))
        return rgb.copy(), depth.copy(), f"synthetic frame {k}"

    # ------------------------------------------------------------------ ground truth
    def scene_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (3,) corners of the building's interior (m)."""
        return self._shell[0].copy(), self._shell[1].copy()

    def gt_mesh(self):
        """trimesh.Trimesh of exactly the visible surfaces (faces split where boxes meet, hidden
        parts removed), normals facing free space, with per-vertex colours."""
        import trimesh
        quads, axes, signs, boxes = [], [], [], []
        slo, shi = self._shell
        faces = [(a, slo[a], 1.0, slo, shi, -1) for a in range(3)] + [(a, shi[a], -1.0, slo, shi, -1) for a in range(3)]
        for b, (lo, hi) in enumerate(zip(self.box_lo, self.box_hi)):
            faces += [(a, lo[a], -1.0, lo, hi, b) for a in range(3)] + [(a, hi[a], 1.0, lo, hi, b) for a in range(3)]
        for a, c, s, lo, hi, b in faces:
            q = self._visible_cells(a, c, s, lo, hi)
            quads.append(q)
            axes += [a] * len(q)
            signs += [s] * len(q)
            boxes += [b] * len(q)
        quads = np.concatenate(quads)  # (Q, 4, 3) counter-clockwise seen from the normal side
        V = quads.reshape(-1, 3)
        base = 4 * np.arange(len(quads))[:, None]
        F = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
        ax, sg, bx = (np.repeat(np.asarray(x), 4) for x in (axes, signs, boxes))
        col = self.shade(V, ax, sg, bx)
        colors = np.concatenate([(col * 255).astype(np.uint8), np.full((len(V), 1), 255, np.uint8)], 1)
        return trimesh.Trimesh(V, F, vertex_colors=colors, process=False)

    def _visible_cells(self, a, c, s, lo, hi):
        """Quads (Q, 4, 3) of the face {x_a = c} of box [lo, hi] that are not covered."""
        u, v = (a + 1) % 3, (a + 2) % 3
        eps = 1e-6
        touch = (self.box_lo[:, a] - eps <= c) & (c <= self.box_hi[:, a] + eps)
        cuts = []
        for ax in (u, v):
            k = np.concatenate([[lo[ax], hi[ax]], self.box_lo[touch, ax], self.box_hi[touch, ax]])
            cuts.append(np.unique(k[(k >= lo[ax]) & (k <= hi[ax])]))
        gu, gv = np.meshgrid(0.5 * (cuts[0][1:] + cuts[0][:-1]), 0.5 * (cuts[1][1:] + cuts[1][:-1]), indexing="ij")
        iu, iv = np.meshgrid(np.arange(len(cuts[0]) - 1), np.arange(len(cuts[1]) - 1), indexing="ij")
        q = np.zeros((gu.size, 3))
        q[:, a], q[:, u], q[:, v] = c + s * 1e-4, gu.ravel(), gv.ravel()
        slo, shi = self._shell
        inside = ((q[:, None] > self.box_lo[None]) & (q[:, None] < self.box_hi[None])).all(2).any(1)
        keep = ((q > slo) & (q < shi)).all(1) & ~inside
        iu, iv = iu.ravel()[keep], iv.ravel()[keep]
        u0, u1, v0, v1 = cuts[0][iu], cuts[0][iu + 1], cuts[1][iv], cuts[1][iv + 1]
        corners = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        if s < 0:
            corners = corners[::-1]
        quad = np.zeros((len(iu), 4, 3))
        quad[:, :, a] = c
        for n, (cu, cv) in enumerate(corners):
            quad[:, n, u], quad[:, n, v] = cu, cv
        return quad


def _hsv(h, s, v) -> np.ndarray:
    """HSV in [0, 1] -> RGB (3,) in [0, 1]."""
    k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
    return v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)


def _resample(poly, step) -> np.ndarray:
    """Points every ``step`` metres along a polyline (P, 2) (endpoints included)."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(int(round(s[-1] / step)), 1)
    q = np.linspace(0, s[-1], n + 1)
    return np.stack([np.interp(q, s, poly[:, k]) for k in range(poly.shape[1])], 1)


def _circular_smooth(x, sigma) -> np.ndarray:
    """Gaussian smoothing (std ``sigma`` samples) of a closed sequence x (N, D) via FFT."""
    n = len(x)
    k = np.minimum(np.arange(n), n - np.arange(n))
    g = np.exp(-0.5 * (k / sigma) ** 2)
    g /= g.sum()
    return np.real(np.fft.ifft(np.fft.fft(x, axis=0) * np.fft.fft(g)[:, None], axis=0))
