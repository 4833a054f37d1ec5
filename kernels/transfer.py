"""Small host-to-device uploads that do not stall the GPU."""
from __future__ import annotations

import torch


def upload(rows, dtype: torch.dtype, device) -> torch.Tensor:
    """``rows`` (nested Python numbers or a host tensor) as a ``dtype`` tensor on ``device``.
    On CUDA it goes through pinned memory with a non-blocking copy: a copy from pageable memory
    would wait for the device to finish all queued work first (a host-device synchronisation)."""
    t = rows.to(dtype) if isinstance(rows, torch.Tensor) else torch.tensor(rows, dtype=dtype)
    device = torch.device(device)
    if device.type != "cuda":
        return t.to(device)
    return t.pin_memory().to(device, non_blocking=True)
