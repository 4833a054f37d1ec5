"""Helpers shared by the whole-system benchmarks (long_sequence.py, quality.py): memory meters,
the paper's result table and JSON output."""
from __future__ import annotations

import json
import math
import pathlib

import torch

#: the columns of the paper's tables: (heading, metrics section, key)
PAPER_COLUMNS = [("Acc. [cm]", "mesh", "accuracy_cm"), ("Comp. [cm]", "mesh", "completion_cm"),
                 ("Comp. ratio [%]", "mesh", "completion_ratio_pct"), ("ATE mean [cm]", "ate", "mean_cm"),
                 ("ATE RMSE [cm]", "ate", "rmse_cm")]


def _proc_status_mb(key: str) -> float:
    """A kB field of /proc/self/status in MiB (NaN where /proc is absent)."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


class MemoryMeter:
    """Peak GPU memory (``torch.cuda.max_memory_allocated``) and peak resident set size (VmHWM)
    of this process since the last :meth:`reset`, and both as they stand now, in MiB."""

    def __init__(self, device: torch.device):
        self.cuda = torch.device(device).type == "cuda"
        self.device = device

    def reset(self) -> None:
        if self.cuda:
            torch.cuda.reset_peak_memory_stats(self.device)
        try:
            pathlib.Path("/proc/self/clear_refs").write_text("5")    # Linux: VmHWM := VmRSS
        except OSError:
            pass

    def peaks(self) -> dict:
        out = {"rss_peak_mb": _proc_status_mb("VmHWM"), "rss_mb": _proc_status_mb("VmRSS")}
        if self.cuda:
            out["gpu_peak_mb"] = torch.cuda.max_memory_allocated(self.device) / 2**20
            out["gpu_mb"] = torch.cuda.memory_allocated(self.device) / 2**20      # held between frames
            out["gpu_reserved_peak_mb"] = torch.cuda.max_memory_reserved(self.device) / 2**20
        return out


def evaluate_run(result, dataset, slam, ate: dict | None = None) -> dict:
    """plgslam.runner.evaluate plus ``mesh_faces``; where the mesh metrics fail (e.g. no mesh
    point inside the GT cameras' view) the other metrics, with the reason as ``mesh_error``.
    ``ate``: the run's :func:`plgslam.runner.trajectory_error`, when already computed."""
    import trimesh

    from plgslam.runner import evaluate
    faces = len(result.mesh.faces)
    try:
        return {**evaluate(result, dataset, slam, ate=ate), "mesh_faces": faces}
    except ValueError as e:
        result.mesh = trimesh.Trimesh()
        return {**evaluate(result, dataset, slam, ate=ate), "mesh_faces": faces, "mesh_error": str(e)}


def evaluate_state(slam, dataset, mesh) -> dict:
    """:func:`evaluate_run` of a loaded SLAM state's trajectory with ``mesh`` (e.g. meshed again
    under another rule), against the first frames of ``dataset``."""
    import numpy as np

    from plgslam.slam import SLAMResult
    gt = np.asarray(dataset.gt_poses())[:len(slam.refs)]
    return evaluate_run(SLAMResult(np.array(slam.timestamps), slam.trajectory(), mesh, {}, list(slam.failures), gt),
                        dataset, slam)


def _cell(metrics: dict, section: str, key: str) -> str:
    v = metrics.get(section, {}).get(key)
    return "-" if v is None else f"{v:.2f}"


def paper_table(results: dict, extra: list[tuple[str, callable]] = ()) -> str:
    """Markdown table, one row per entry of ``results`` (name -> metrics dict as written by
    plgslam.runner.evaluate), in the paper's columns plus ``extra`` (heading, row -> text)."""
    heads = ["setting"] + [h for h, _, _ in PAPER_COLUMNS] + [h for h, _ in extra]
    rows = ["| " + " | ".join(heads) + " |", "|" + " --- |" * len(heads)]
    for name, m in results.items():
        if "error" in m or m.get("incomplete"):
            why = m.get("error") or f"incomplete: {m.get('frames_done')} of {m.get('frames_total')} frames"
            rows.append(f"| {name} | {why[:80]} |" + " |" * (len(heads) - 2))
            continue
        cells = [_cell(m, s, k) for _, s, k in PAPER_COLUMNS] + [fn(m) for _, fn in extra]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def write_json(path, data: dict) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float))
    tmp.replace(path)


def read_json(path) -> dict:
    path = pathlib.Path(path)
    return json.loads(path.read_text()) if path.is_file() else {}
