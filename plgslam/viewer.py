"""A live view of a run in the rerun viewer (``pip install plgslam[viz]``), or a recording of it.

    v = Viewer("live")          # spawns the viewer; Viewer("run.rrd") records to a file instead
    v.frame(i, slam, frame)     # after each tracked frame: pose + frustum, RGB, depth, rendered depth, path
    v.mesh(slam, "final")       # a mesh (also logged by frame() at each submap switch)
    v.close()

Entities: ``world/camera`` (pose, pinhole, ``rgb``, ``depth``, ``rendered_depth``),
``world/trajectory``, ``world/submaps/<k>`` (a submap's mesh when the camera leaves it),
``world/mesh`` (the fused mesh at the end). Timeline ``frame``.
"""
from __future__ import annotations

import numpy as np


def _rerun():
    try:
        import rerun
    except ImportError:
        raise RuntimeError("the viewer needs rerun-sdk: pip install 'plgslam[viz]' (or pip install rerun-sdk)") from None
    return rerun


class Viewer:
    """Streams a run to rerun: ``target`` 'live' spawns the viewer, a path ending in .rrd records
    to that file. The depth is rendered from the map every ``render_every`` frames at
    ``render_scale`` of the image size (0: never)."""

    def __init__(self, target: str = "live", render_every: int = 5, render_scale: float = 0.5):
        rr = self.rr = _rerun()
        if target != "live" and not str(target).endswith(".rrd"):
            raise ValueError(f"--viewer: expected nothing (a live viewer) or a file ending in .rrd, got {target!r}")
        self.rec = rr.RecordingStream("plgslam")
        if target == "live":
            self.rec.spawn()
        else:
            self.rec.save(str(target))
        self.render_every, self.render_scale = int(render_every), float(render_scale)
        self._events = 0
        self._pinhole = None
        self._submap_meshes: list[str] = []

    def frame(self, i: int, slam, frame) -> None:
        """Log frame ``i`` (a :class:`plgslam.datasets.Frame`) as ``slam`` tracked it, and the mesh of
        the submap it left where a switch happened since the last call."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(i))
        poses = slam.trajectory()
        if not len(poses):
            return
        T = poses[-1]
        h, w = frame.depth.shape
        if self._pinhole is None:
            K = slam.K.detach().cpu().double().numpy()
            self._pinhole = K
            rec.log("world/camera", rr.Pinhole(image_from_camera=K, resolution=[w, h],
                                               camera_xyz=rr.ViewCoordinates.RDF), static=True)
        if np.isfinite(T).all():
            rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log("world/camera/rgb", rr.Image(np.asarray(frame.rgb)))
        rec.log("world/camera/depth", rr.DepthImage(np.asarray(frame.depth, np.float32), meter=1.0))
        if self.render_every and i % self.render_every == 0:
            rec.log("rendered_depth", rr.DepthImage(self._render(slam, T, h, w), meter=1.0))
        ok = np.isfinite(poses).all((1, 2))
        rec.log("world/trajectory", rr.LineStrips3D([poses[ok, :3, 3]]))
        self._switches(slam)

    def _render(self, slam, T, h: int, w: int) -> np.ndarray:
        """(h', w') depth rendered from the active map at T_wc ``T``, at ``render_scale``."""
        import torch

        from .render import render_image
        s = self.render_scale
        hh, ww = max(1, int(h * s)), max(1, int(w * s))
        K = slam.K.clone()
        K[:2] *= torch.tensor([[ww / w], [hh / h]], dtype=K.dtype, device=K.device)
        field = slam.field
        Tt = torch.as_tensor(T, dtype=torch.float32, device=slam.device)
        d, _ = render_image(field, Tt, K, hh, ww, slam.cfg.render, max_depth=slam.max_depth)
        return d.cpu().numpy().astype(np.float32)

    def _switches(self, slam) -> None:
        """The mesh of each submap left since the last call (a switch is an event on a new frame)."""
        events = slam.events
        for f, what, sub in events[self._events:]:
            if what in ("allocated", "reactivated"):
                left = self._left_submap(events, f)
                if left is not None:
                    self.mesh(slam, f"submaps/{left}", submap=left)
                    self._submap_meshes.append(f"submaps/{left}")
        self._events = len(events)

    @staticmethod
    def _left_submap(events, frame: int):
        """The submap active before the switch at ``frame`` (None at the first)."""
        before = [sub for f, what, sub in events if f < frame and what in ("allocated", "reactivated")]
        return before[-1] if before else None

    def mesh(self, slam, name: str = "mesh", submap: int | None = None) -> None:
        """Log ``slam``'s fused mesh (or one ``submap``'s) as ``world/<name>``."""
        self._log_mesh(name, slam.mesh(submap=submap))

    def _log_mesh(self, name: str, m) -> None:
        """A trimesh (vertex colours where it has them) as ``world/<name>``."""
        if not len(m.faces):
            return
        colors = np.asarray(m.visual.vertex_colors)[:, :3] if m.visual.kind == "vertex" else None
        self.rec.log(f"world/{name}", self.rr.Mesh3D(vertex_positions=np.asarray(m.vertices, np.float32),
                                                     triangle_indices=np.asarray(m.faces, np.uint32),
                                                     vertex_colors=colors))

    def finish(self, slam, mesh=None) -> None:
        """At the end: the fused mesh (``mesh`` when already made) replaces the per-submap ones."""
        for name in self._submap_meshes:
            self.rec.log(f"world/{name}", self.rr.Clear(recursive=False))
        if mesh is None:
            self.mesh(slam)
        else:
            self._log_mesh("mesh", mesh)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
