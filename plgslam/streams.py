"""CUDA streams of the threaded mode: tracking on its own stream, mapping on the default one.

On one stream the tracker's per-frame checks (host-device syncs) wait for whatever the mapping
thread has queued, and mapping's kernels queue behind the tracker's. With :class:`Handoff` on,
the caller's thread tracks on a stream of its own; a tensor made on one side and read on the
other crosses with an event (the reader's stream waits for it) and ``record_stream`` (the
allocator does not reuse its memory while the reader may still use it). Off, or on the CPU,
every method is a no-op.
"""
from __future__ import annotations

import contextlib

import torch


class Handoff:
    """The tracking stream of a threaded run on ``device`` (None when off)."""

    def __init__(self, device: torch.device, enabled: bool):
        self.on = bool(enabled) and device.type == "cuda"
        self.device = device
        self.stream = torch.cuda.Stream(device=device) if self.on else None

    def tracking(self):
        """Context: work in it goes on the tracking stream."""
        return torch.cuda.stream(self.stream) if self.on else contextlib.nullcontext()

    def mark(self) -> torch.cuda.Event | None:
        """An event after the work queued so far on the current stream (None when off)."""
        if not self.on:
            return None
        ev = torch.cuda.Event()
        ev.record(torch.cuda.current_stream(self.device))
        return ev

    def adopt(self, tensors, event: torch.cuda.Event | None) -> None:
        """Make ``tensors``, made on another stream up to ``event``, safe to read on the current one."""
        if not self.on:
            return
        cur = torch.cuda.current_stream(self.device)
        if event is not None:
            cur.wait_event(event)
        for t in tensors:
            if isinstance(t, torch.Tensor) and t.is_cuda:
                t.record_stream(cur)

    def after_default(self) -> None:
        """The current stream waits for all work queued on the device's default stream (used
        while the mapping thread is idle: before it starts)."""
        if self.on:
            torch.cuda.current_stream(self.device).wait_stream(torch.cuda.default_stream(self.device))


def field_tensors(field) -> list[torch.Tensor]:
    """Every parameter and buffer of a module."""
    return [*field.parameters(), *field.buffers()]
