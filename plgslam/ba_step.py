"""One bundle-adjustment iteration's inputs and its loss + backward, run eagerly or replayed
from a captured CUDA graph (:class:`BAStep`).

An iteration reads fixed-shape tensors only (:class:`BAInputs`): the window's frames, base
poses and their free mask, the pose update being optimised, the SIFT matches padded to a
power of two, and one iteration's rays with their sample depths, all drawn before the loop
(:func:`draw_rays`). A captured graph replays the loss and its backward over those tensors;
the optimiser steps and the smoothness term stay eager (a few launches each).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from .graphs import capture, graph_backend
from .keyframes import FrameBatch

#: iterations whose rays are drawn at once (their sample depths: iterations x rays x samples floats)
DRAW_BLOCK = 16


@dataclass
class Rays:
    """Rays of one iteration: slot (n,), pixel uv (n, 2), observed colour (n, 3) and depth (n,),
    sample depths z (n, K); or of several iterations, each with a leading (iterations,) axis."""
    which: torch.Tensor
    uv: torch.Tensor
    col: torch.Tensor
    dep: torch.Tensor
    z: torch.Tensor

    def __getitem__(self, k: int) -> "Rays":
        return Rays(*(getattr(self, f.name)[k] for f in fields(self)))

    def copy_(self, other: "Rays") -> None:
        for f in fields(self):
            getattr(self, f.name).copy_(getattr(other, f.name))


def draw_rays(batch: FrameBatch, n: int, iters: int, generator: torch.Generator, sample_depths, seed: int):
    """Yield the rays of ``iters`` iterations, ``n`` an iteration spread over ``batch``'s slots
    (pixels from ``generator``, on the batch's device), drawn :data:`DRAW_BLOCK` iterations at a
    time: ``sample_depths(depth (m,), seed) -> (m, K)`` gives their sample depths, the seed of a
    block being ``seed`` plus the index of its first iteration."""
    for start in range(0, iters, DRAW_BLOCK):
        m = min(DRAW_BLOCK, iters - start)
        which, uv, col, dep = batch.sample(n, generator, repeats=m)
        z = sample_depths(dep, seed + start)
        block = Rays(which.view(m, n), uv.view(m, n, 2), col.view(m, n, 3), dep.view(m, n), z.view(m, n, -1))
        for k in range(m):
            yield block[k]


@dataclass
class BAInputs:
    """What one BA iteration reads (S frame slots, n rays, M match slots)."""
    rgb: torch.Tensor                     #: (S, H, W, 3) frames
    depth: torch.Tensor                   #: (S, H, W)
    base: torch.Tensor                    #: (S, 4, 4) poses before the call
    free: torch.Tensor                    #: (S, 1) 1 where the pose is optimised
    delta: torch.Tensor                   #: (S, 6) pose update, a leaf (requires grad when poses move)
    matches: tuple | None                 #: (slot_a (M,), slot_b (M,), P_a (M, 3), uv_b (M, 2)) or None
    weight: torch.Tensor | None           #: (M,) 1 for a match, 0 for padding (None: no padding)
    rays: Rays                            #: this iteration's rays

    @classmethod
    def make(cls, batch: FrameBatch, base, free, packed, rays: Rays, poses: bool, pad: bool) -> "BAInputs":
        """The inputs of a call; ``pad``: the matches padded to a power of two (a graph's shapes)."""
        delta = torch.zeros(base.shape[0], 6, device=base.device, requires_grad=poses)
        matches, weight = _padded(packed, pad)
        return cls(batch.rgb, batch.depth, base, free, delta, matches, weight, rays)

    def key(self) -> tuple:
        """The shapes a captured graph is bound to."""
        m = None if self.matches is None else self.matches[0].shape[0]
        return (tuple(self.rgb.shape), self.delta.requires_grad, m, tuple(self.rays.z.shape))

    def static_copy(self) -> "BAInputs":
        """Tensors of their own, to hold a graph's inputs."""
        clone = lambda t: None if t is None else t.detach().clone()        # noqa: E731
        delta = self.delta.detach().clone().requires_grad_(self.delta.requires_grad)
        matches = None if self.matches is None else tuple(clone(t) for t in self.matches)
        return BAInputs(clone(self.rgb), clone(self.depth), clone(self.base), clone(self.free), delta, matches,
                        clone(self.weight), Rays(*(clone(getattr(self.rays, f.name)) for f in fields(Rays))))

    @torch.no_grad()
    def load(self, other: "BAInputs") -> None:
        """Copy ``other``'s values in (same :meth:`key`); the pose update starts at zero."""
        for name in ("rgb", "depth", "base", "free"):
            getattr(self, name).copy_(getattr(other, name))
        self.delta.zero_()
        if self.matches is not None:
            for a, b in zip(self.matches, other.matches):
                a.copy_(b)
            self.weight.copy_(other.weight)


def _padded(packed, pad: bool):
    """(matches, weight) of :func:`plgslam.losses.pack_matches` output: as they are (no weight)
    unless ``pad``, else padded with zero-weight copies of slot 0's origin to a power of two (>= 64)."""
    if packed is None or not pad:
        return packed, None
    m = packed[0].shape[0]
    size = max(64, 1 << (m - 1).bit_length())
    weight = torch.zeros(size, device=packed[0].device)
    weight[:m] = 1
    out = []
    for t in packed:
        full = t.new_zeros((size, *t.shape[1:]))
        full[:m] = t
        out.append(full)
    return tuple(out), weight


class BAStep:
    """The loss and backward of one BA iteration over :class:`BAInputs`:
    ``loss_fn(inputs) -> ()`` renders the rays ``a:b`` of each (field, a, b) of ``spans``.

    ``graph=True`` (CUDA): captured after one eager run on its own static inputs; the first
    replay must give the eager run's loss, else :class:`GraphMismatch`. A call copies the
    iteration's rays in, runs (or replays), and points each parameter's ``.grad`` at what it wrote.
    """

    def __init__(self, loss_fn, inputs: BAInputs, spans: list, graph: bool):
        self.loss_fn, self.graph = loss_fn, None
        self.fields = [f for f, _, _ in spans]
        self.inputs = inputs.static_copy() if graph else inputs
        self.params = [p for f in self.fields for p in f.parameters() if p.requires_grad]
        if self.inputs.delta.requires_grad:
            self.params.append(self.inputs.delta)
        self.signature = self._signature(spans, inputs)
        if graph:
            self._capture()

    @staticmethod
    def _signature(spans, inputs: BAInputs) -> tuple:
        """What a graph is bound to: the fields (their parameters' memory, layouts), the ray
        spans and the input shapes."""
        return (tuple((id(f), a, b, f.layout, tuple(p.data_ptr() for p in f.parameters())) for f, a, b in spans),
                inputs.key())

    def fits(self, spans, inputs: BAInputs) -> bool:
        """Whether this captured step runs these spans over inputs shaped like ``inputs``."""
        return self.graph is not None and self._signature(spans, inputs) == self.signature

    @property
    def delta(self) -> torch.Tensor:
        """(S, 6) the pose update the step differentiates (optimise this tensor)."""
        return self.inputs.delta

    def _run(self) -> torch.Tensor:
        for p in self.params:
            p.grad = None
        loss = self.loss_fn(self.inputs)
        loss.backward()
        return loss.detach()

    def _capture(self) -> None:
        backends = [f.backend for f in self.fields]
        for f in self.fields:                    # Taichi launches outside torch's stream
            f.backend = graph_backend(f.backend)
        try:
            stream = torch.cuda.Stream(device=self.inputs.base.device)
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):        # compiles kernels; the optimisers' first gradients
                eager = self._run()
            torch.cuda.current_stream().wait_stream(stream)
            self.graph, self.loss = capture(self._run, stream, warmup=0)
            self.grads = [p.grad for p in self.params]
            self.graph.replay()
            if not torch.allclose(self.loss, eager, rtol=1e-4, atol=1e-6):
                raise GraphMismatch(f"the BA step's replay gives loss {float(self.loss):.6g}, "
                                    f"eager execution {float(eager):.6g}")
        finally:
            for f, b in zip(self.fields, backends):
                f.backend = b

    def __call__(self, rays: Rays) -> torch.Tensor:
        """() loss of the iteration over ``rays``, its gradients in the parameters' ``.grad``."""
        if self.graph is None:
            self.inputs.rays = rays
            return self._run()
        self.inputs.rays.copy_(rays)
        self.graph.replay()
        for p, g in zip(self.params, self.grads):
            p.grad = g
        return self.loss


class GraphMismatch(RuntimeError):
    """A captured graph's replay disagreed with eager execution."""
