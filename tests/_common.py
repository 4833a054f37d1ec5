"""Shared test helpers: devices, kernel backends and seeded generators (used by benchmarks too)."""
import pytest
import torch

from plgslam import ops

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def kernel_backends(op: str) -> list[str]:
    """Backends other than the torch reference that implement ``op`` here."""
    return [b for b in ops.available_backends(op) if b != "torch"]


def backend_device_params(op: str):
    """pytest params (backend, device) for every kernel backend on every device."""
    return [pytest.param(b, d, id=f"{b}-{d}") for b in kernel_backends(op) for d in DEVICES]


def seeded(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


#: a small, fast SLAM configuration: 8-channel planes at 0.24/0.12 m, few pixels and iterations
FAST_SLAM = ["device=cpu", "backend=torch", "tracking.pixels=200", "tracking.iters=5", "mapping.pixels=400",
             "mapping.iters=5", "mapping.first_iters=20", "global_ba.iters=3", "global_ba.final_rounds=0", "mapping.final_iters=0", "submaps.init_iters=10",
             "field.channels=8", "field.geo_voxels=[0.24,0.12]", "field.app_voxels=[0.24,0.12]",
             "render.n_stratified=16", "mesh.voxel=0.1"]
