"""RGB-D datasets: lazy loaders for TUM, Replica, ScanNet, 7-Scenes, Azure/Apartment, a generic
folder, and a procedural synthetic scene with exact ground truth.

>>> ds = open_dataset("demo")                       # SyntheticScene()
>>> ds = open_dataset("data/tum_fr3_teddy", stride=2, resize=0.5)
>>> f = ds[0]; f.rgb.shape, f.depth.dtype, f.pose  # (240, 320, 3), float32, (4, 4) T_wc
"""
from __future__ import annotations

from pathlib import Path

from .azure import AzureDataset
from .base import DatasetError, Frame, Intrinsics, RGBDDataset
from .folder import FolderDataset, find_intrinsics_file
from .replica import ReplicaDataset
from .scannet import ScanNetDataset
from .sevenscenes import SevenScenesDataset
from .synthetic import SyntheticScene
from .tum import TUMDataset

__all__ = ["DatasetError", "Frame", "Intrinsics", "RGBDDataset", "open_dataset", "detect_format", "format_of", "LOADERS",
           "TUMDataset", "ReplicaDataset", "ScanNetDataset", "SevenScenesDataset", "AzureDataset",
           "FolderDataset", "SyntheticScene"]

LOADERS = {"tum": TUMDataset, "replica": ReplicaDataset, "scannet": ScanNetDataset,
           "7scenes": SevenScenesDataset, "azure": AzureDataset, "folder": FolderDataset,
           "synthetic": SyntheticScene}


def format_of(dataset) -> str | None:
    """The LOADERS key of ``dataset``'s loader class (None: another class)."""
    return next((k for k, cls in LOADERS.items() if type(dataset) is cls), None)


def detect_format(root) -> str | None:
    """Name of the layout of folder ``root`` (a key of LOADERS) or None."""
    r = Path(root)
    has = lambda *names: all((r / n).exists() for n in names)  # noqa: E731
    if has("rgb.txt", "depth.txt") or has("associations.txt", "rgb", "depth"):
        return "tum"
    if (r / "results").is_dir() and any((r / "results").glob("frame*")):
        return "replica"
    if has("color", "depth", "intrinsic") or has("frames/color", "frames/depth") or has("color", "depth", "pose"):
        return "scannet"
    if any(r.glob("frame-*.color.*")) or any(r.glob("seq-*/frame-*.color.*")):
        return "7scenes"
    if (has("rgb", "depth") or has("color", "depth")) and find_intrinsics_file(r):
        return "folder"
    if has("color", "depth"):
        return "azure"
    return None


def open_dataset(path, format: str | None = None, **options) -> RGBDDataset:
    """Open ``path`` ('demo' for the synthetic scene) with its layout detected from the folder
    contents (or forced by ``format``, a key of LOADERS); ``options`` go to the loader."""
    if str(path) == "demo" or format == "synthetic":
        return SyntheticScene(**options)
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder" if not root.exists() else f"{root}: not a folder")
    entries = sorted(p.name for p in root.iterdir())
    if not entries:
        raise DatasetError(f"{root}: empty folder")
    fmt = format or detect_format(root)
    if fmt not in LOADERS:
        shown = ", ".join(entries[:8]) + (", ..." if len(entries) > 8 else "")
        raise DatasetError(f"{root}: unrecognised dataset layout (contents: {shown}); expected TUM (rgb.txt, "
                           "depth.txt), Replica (results/), ScanNet (color/, depth/, pose/, intrinsic/), 7-Scenes "
                           "(seq-XX/frame-*), Azure (color/, depth/) or a folder (rgb/, depth/, intrinsics.txt)"
                           if fmt is None else f"unknown format {fmt!r}; choose from {sorted(LOADERS)}")
    return LOADERS[fmt](root, **options)
