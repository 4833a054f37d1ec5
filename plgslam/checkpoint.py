"""Checkpoints: a run's state in a file that loading cannot turn into code.

A checkpoint is a zip archive (stored, not compressed) of

- ``meta.json``: format name and version, the plgslam version, the resolved config, the
  intrinsics, the frame and submap counts;
- ``state.pt``: the rest of :meth:`plgslam.SLAM.state_dict`, without the fields;
- ``submap-NNNN.pt``: each submap's field, ``{"cells", "state"}``.

The ``.pt`` members hold tensors, numbers, strings and lists, tuples and dicts of them only,
and are read with ``torch.load(weights_only=True)``, which builds exactly those and refuses
anything else: no class or function named in a file is ever called. A file is written to a
temporary name of its own, synced to disk and renamed over the old one, so a crash or a full
disk while saving keeps the previous checkpoint.
"""
from __future__ import annotations

import io
import json
import os
import pathlib
import pickle
import tempfile
import warnings
import zipfile
from dataclasses import fields, is_dataclass

import torch

FORMAT, VERSION = "plgslam-checkpoint", 2
META, STATE = "meta.json", "state.pt"

#: settings that fix the shapes of a saved field: a checkpoint continues only with the same values
SHAPE_KEYS = ("field.geo_voxels", "field.app_voxels", "field.channels", "field.oneblob_bins",
              "field.joint_encoding", "field.hidden", "field.layers", "field.latent")


class CheckpointError(ValueError):
    """A file that is no checkpoint this plgslam can load, or that does not fit the config asked for."""


class WriteError(OSError):
    """A file could not be written (disk full, no permission); the previous one is kept. One line."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def submap_member(i: int) -> str:
    return f"submap-{i:04d}.pt"


def load_tensors(source, what) -> object:
    """``torch.load(source, weights_only=True)`` on the CPU; CheckpointError naming ``what`` if the
    data holds anything but tensors and plain containers (or is no PyTorch file)."""
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{what} holds objects other than tensors and plain containers; refused, as "
                              f"loading it could run code ({first})") from None
    except (RuntimeError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise CheckpointError(f"{what} cannot be read ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


# ---- writing ---------------------------------------------------------------------------------
def atomic_write(path, write) -> None:
    """Call ``write(f)`` on a new file beside ``path`` (a name unique to this process), sync it to
    disk, then rename it to ``path``. On any failure the temporary file is removed and ``path``
    is left as it was; an OSError is raised again as one line naming ``path``."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        pathlib.Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            err = WriteError(f"cannot write {path}: {e.strerror or e}")
            err.errno = e.errno
            raise err from None
        raise
    _sync_folder(path.parent)


def _sync_folder(folder: pathlib.Path) -> None:
    """Make a rename in ``folder`` durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write(path, meta: dict, state: dict, fields_) -> None:
    """Write a checkpoint: ``meta`` (JSON-able), ``state`` (tensors and plain containers) and the
    submaps' fields, each a ``{"cells", "state"}`` dict or the path of a spill file holding one."""
    def put(f):
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            z.writestr(META, json.dumps({**meta, "format": FORMAT, "version": VERSION}, indent=1))
            with z.open(STATE, "w", force_zip64=True) as m:
                torch.save(state, m)
            for i, fld in enumerate(fields_):
                if isinstance(fld, (str, pathlib.Path)):
                    z.write(fld, submap_member(i))
                else:
                    with z.open(submap_member(i), "w", force_zip64=True) as m:
                        torch.save(fld, m)
    atomic_write(path, put)


def save(slam, path) -> None:
    """Write ``slam``'s checkpoint to ``path`` (see the module docstring). The run must stand
    between two frames: the state inside a frame that raised cannot be continued exactly."""
    from . import __version__
    if not slam.resumable:
        raise CheckpointError(f"not writing {path}: the run stopped inside frame {len(slam.refs)}, and that "
                              "state cannot be continued exactly (the last checkpoint is kept)")
    state = slam.state_dict(fields=False)
    meta = {"plgslam": __version__, "config": state.pop("config"), "intrinsics": state.pop("intrinsics"),
            "frames": len(state["refs"]), "submaps": len(state["submaps"]["submaps"])}
    write(path, meta, state, [s.saved_state() if s.in_memory else s.path for s in slam.submaps.submaps])


# ---- reading ---------------------------------------------------------------------------------
def read_meta(path) -> tuple[dict, set]:
    """(meta, member names) of the checkpoint ``path``, reading only its meta.json; CheckpointError
    (one line) for a file that is not a checkpoint of this format."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist" if not path.exists()
                                else f"checkpoint {path} is not a file")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path} is not a plgslam checkpoint (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            raw = z.read(META) if META in names else None
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(f"{path} cannot be read ({e})") from None
    if raw is None:
        if STATE in names:
            raise CheckpointError(f"{path} was written by an older plgslam (checkpoint format 1), which this "
                                  "version refuses to load: such files may hold code; start the run again")
        kind = "a PyTorch file" if any(n.endswith("data.pkl") for n in names) else "a zip archive"
        raise CheckpointError(f"{path} is not a plgslam checkpoint ({kind} without {META})")
    return _meta(path, raw), names


def read(path):
    """(meta, state, field_of) of the checkpoint ``path``: its meta.json, its state (with the
    config and intrinsics of meta.json), and i -> submap i's ``{"cells", "state"}``, read when
    asked for. CheckpointError (one line) for a file that is not a checkpoint of this format."""
    path = pathlib.Path(path)
    meta, names = read_meta(path)

    def member(name):
        if name not in names:
            raise CheckpointError(f"{path} is incomplete: {name} is missing")
        with zipfile.ZipFile(path) as z:         # one member's bytes at a time: faster than reading through the zip
            data = z.read(name)
        return load_tensors(io.BytesIO(data), f"{path} ({name})")
    state = member(STATE)
    if not isinstance(state, dict) or "refs" not in state:
        raise CheckpointError(f"{path} is not a plgslam checkpoint ({STATE} holds no run state)")
    state.update(config=meta["config"], intrinsics=meta["intrinsics"])
    return meta, state, lambda i: member(submap_member(i))


def _meta(path, raw: bytes) -> dict:
    try:
        meta = json.loads(raw)
    except ValueError as e:
        raise CheckpointError(f"{path}: {META} is not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a plgslam checkpoint ({META} names no format {FORMAT!r})")
    if meta.get("version") != VERSION:
        newer = isinstance(meta.get("version"), int) and meta["version"] > VERSION
        raise CheckpointError(f"{path} has checkpoint format {meta.get('version')!r}; this plgslam reads format "
                              f"{VERSION} only" + (" (update plgslam)" if newer else ""))
    if not isinstance(meta.get("config"), dict) or "intrinsics" not in meta:
        raise CheckpointError(f"{path}: {META} lacks the config or the intrinsics")
    return meta


def saved_config(config: dict):
    """The SLAMConfig of a checkpoint's config dict. Keys this version does not know (a setting
    retired since the file was written) are dropped with a warning naming them."""
    from .config import SLAMConfig, merge
    dropped: list[str] = []
    cfg = merge(SLAMConfig(), _known(SLAMConfig(), config, dropped))
    if dropped:
        warnings.warn(f"the checkpoint's settings {', '.join(sorted(dropped))} are not settings of this plgslam; ignored",
                      stacklevel=2)
    return cfg


def _known(cfg, d: dict, dropped: list, prefix: str = "") -> dict:
    names = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
    dropped += [prefix + k for k in d if k not in names]
    return {k: (_known(names[k], v, dropped, f"{prefix}{k}.") if is_dataclass(names[k]) and isinstance(v, dict) else v)
            for k, v in d.items() if k in names}


def flat(cfg, prefix: str = "") -> dict:
    """{"section.key": value} of a config dataclass."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out.update(flat(v, f"{prefix}{f.name}.") if is_dataclass(v) else {f"{prefix}{f.name}": v})
    return out


def config_changes(old, new) -> list[str]:
    """``["mapping.iters 15 -> 20", ...]``: the settings of config ``new`` that differ from ``old``."""
    a, b = flat(old), flat(new)
    return [f"{k} {a[k]!r} -> {b[k]!r}" for k in b if k in a and a[k] != b[k]]


def load(cls, path, overrides=None, config_file=None, spill_dir=None):
    """A ``cls`` (SLAM) restored from checkpoint ``path``: the saved config with the YAML
    ``config_file`` (or preset) and ``overrides`` applied on top, or a SLAMConfig ``config_file``
    instead of it (the settings of :data:`SHAPE_KEYS` cannot change); with ``spill_dir`` the
    spilled submaps go there."""
    from .config import SLAMConfig, load_config
    path = pathlib.Path(path)
    meta, state, field_of = read(path)
    saved = saved_config(meta["config"])
    if isinstance(config_file, SLAMConfig):
        cfg = load_config(None, overrides, base=config_file)
    else:
        cfg = load_config(config_file, overrides, base=saved)
    fixed = [c for c in config_changes(saved, cfg) if c.split()[0] in SHAPE_KEYS]
    if fixed:
        raise CheckpointError(f"{path} holds fields of other sizes than the config asks for ({'; '.join(fixed)}); "
                              "a run continues with its own field sizes (start a new run instead)")
    slam = cls(cfg)
    if spill_dir is not None:
        pathlib.Path(spill_dir).mkdir(parents=True, exist_ok=True)
        slam.submaps.spill_dir = pathlib.Path(spill_dir)
    try:
        slam.load_state_dict(state, field_of)
    except (KeyError, TypeError, IndexError) as e:
        raise CheckpointError(f"{path} is incomplete or inconsistent ({type(e).__name__}: {e})") from None
    except RuntimeError as e:                    # a state dict of other shapes
        raise CheckpointError(f"{path} does not fit the config: {str(e).splitlines()[0]}") from None
    return slam
