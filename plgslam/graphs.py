"""CUDA-graph capture for tracking: :func:`capture` and :class:`OdometryGraph`.

A captured graph replays a fixed sequence of kernels (torch's and Warp's, both on torch's
stream) from static input buffers, so a frame costs one launch instead of hundreds. The
rendering-loss optimisation's graph is :class:`plgslam.tracker.TrackingGraph`; the odometry's
(pyramid building and every Gauss-Newton step) is :class:`OdometryGraph`.
"""
from __future__ import annotations

from dataclasses import fields, replace

import torch

from . import ops
from .odometry import Level, OdometryParams, Pyramid, align_device, initial_scales


def graph_backend(backend: str) -> str:
    """The kernel backend a CUDA graph can capture: Taichi launches outside torch's stream,
    so ``auto`` uses Warp (or torch without Warp); an explicit ``taichi`` cannot be captured."""
    if backend == "taichi":
        raise RuntimeError("backend='taichi' launches outside torch's CUDA stream and cannot be captured; "
                           "use backend='warp' or 'auto', or tracking.cuda_graph=false")
    if backend == "auto":
        return "warp" if "warp" in ops.available_backends() else "torch"
    return backend


def capture(fn, stream: torch.cuda.Stream, warmup: int = 1):
    """``fn()`` captured on ``stream`` as a CUDA graph after ``warmup`` eager runs there (kernel
    compilation, allocator): (graph, the outputs of fn).

    Like ``torch.cuda.graph`` without its device sync, ``gc.collect`` and ``empty_cache`` (the
    mapping thread keeps running); "thread_local" lets other threads work during the capture."""
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(warmup):
            fn()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.stream(stream):
        graph.capture_begin(capture_error_mode="thread_local")
        try:
            out = fn()
        finally:
            graph.capture_end()
    torch.cuda.current_stream().wait_stream(stream)
    return graph, out


def level_tensors(level: Level) -> list[torch.Tensor]:
    """The tensors of a pyramid level, in the order of its fields."""
    return [getattr(level, f.name) for f in fields(Level)]


class OdometryGraph:
    """:meth:`Pyramid.build` of a frame and :func:`plgslam.odometry.align_device` against a
    reference pyramid, captured as one CUDA graph.

    Static buffers: the frame (rgb (H, W, 3), depth (H, W)), the guess T_ref_cur (4, 4), the
    noise scales (levels, 2) and the reference's level tensors (copied in only when the
    reference changes). A call returns the frame's pyramid, whose tensors the next replay
    overwrites (:meth:`Pyramid.clone` to keep it), and the (46,) packed result for
    :func:`plgslam.odometry.read_result`; it updates the caller's scales as the eager steps do."""

    def __init__(self, rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, ref: Pyramid,
                 params: OdometryParams):
        self.rgb, self.depth, self.K = rgb.detach().clone(), depth.detach().clone(), K.to(depth.device)
        self.T0 = torch.eye(4, dtype=torch.float64, device=depth.device)
        self.scales = initial_scales(len(params.iters), depth.device)
        self.ref, self._ref_src = ref.clone(), ref
        self.requested = params
        self.params = replace(params, backend=graph_backend(params.backend))
        self.n_levels = len(params.iters)
        with ops.trusted_inputs():                   # value checks would sync: not allowed in a capture
            self.graph, (self.pyramid, self.packed) = capture(self._run, torch.cuda.Stream(device=depth.device))

    def _run(self):
        pyr = Pyramid.build(self.rgb, self.depth, self.K, self.n_levels)
        return pyr, align_device(pyr, self.ref, self.T0, self.params, self.scales)

    def fits(self, rgb: torch.Tensor, depth: torch.Tensor, ref: Pyramid, params: OdometryParams) -> bool:
        """Whether this graph runs this frame against ``ref`` with ``params``: same settings, shapes, dtypes."""
        same = lambda a, b: a.shape == b.shape and a.dtype == b.dtype      # noqa: E731
        return (params == self.requested and same(rgb, self.rgb) and same(depth, self.depth)
                and len(ref.levels) == len(self.ref.levels)
                and all(same(a, b) for lr, ls in zip(ref.levels, self.ref.levels)
                        for a, b in zip(level_tensors(lr), level_tensors(ls))))

    @torch.no_grad()
    def __call__(self, rgb: torch.Tensor, depth: torch.Tensor, ref: Pyramid, T0: torch.Tensor,
                 scales: torch.Tensor):
        """(the frame's pyramid, (46,) packed result) for the frame against ``ref`` from ``T0``
        with noise ``scales`` (levels, 2), which it updates in place."""
        self.rgb.copy_(rgb)
        self.depth.copy_(depth)
        self.T0.copy_(T0)
        self.scales.copy_(scales)
        if ref is not self._ref_src:
            for lr, ls in zip(ref.levels, self.ref.levels):
                for src, dst in zip(level_tensors(lr), level_tensors(ls)):
                    dst.copy_(src)
            self._ref_src = ref
        self.graph.replay()
        scales.copy_(self.scales)
        return self.pyramid, self.packed.clone()
