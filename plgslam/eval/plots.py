"""Trajectory and error plots (matplotlib Agg canvases; no global backend change)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_trajectory", "plot_errors", "plot_rgbd"]


def _figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")


def _xyz(p):
    p = np.asarray(p, dtype=np.float64)
    return p[:, :3, 3] if p.ndim == 3 else p


def plot_trajectory(path, est, gt=None, errors_cm=None, title="trajectory (top view)") -> None:
    """Top view of estimated vs GT positions ((N, 4, 4) or (N, 3); either may be None), the
    estimate coloured by ``errors_cm`` (N,). The view plane is the GT's (or estimate's) two
    axes of largest extent."""
    ref = _xyz(gt if gt is not None else est)
    span = np.nanmax(ref, 0) - np.nanmin(ref, 0)
    a, b = np.sort(np.argsort(span)[-2:])
    fig = _figure(6, 5)
    ax = fig.add_subplot()
    if gt is not None:
        g = _xyz(gt)
        ax.plot(g[:, a], g[:, b], "k--", lw=1.2, label="ground truth")
        ax.plot(g[0, a], g[0, b], "ko", ms=5)
    if est is not None:
        e = _xyz(est)
        if errors_cm is not None:
            ax.plot(e[:, a], e[:, b], "-", color="0.6", lw=0.8)
            sc = ax.scatter(e[:, a], e[:, b], c=np.asarray(errors_cm), cmap="viridis", s=12, label="estimate")
            fig.colorbar(sc, ax=ax, label="error [cm]")
        else:
            ax.plot(e[:, a], e[:, b], "-", color="tab:blue", lw=1.2, label="estimate")
    ax.set_xlabel("xyz"[a] + " [m]")
    ax.set_ylabel("xyz"[b] + " [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    _save(fig, path)


def plot_errors(path, timestamps, errors_cm, title="trajectory error") -> None:
    """Error (cm) over time (s, relative to the first timestamp)."""
    t = np.asarray(timestamps, dtype=np.float64)
    e = np.asarray(errors_cm, dtype=np.float64)
    fig = _figure(7, 3)
    ax = fig.add_subplot()
    ax.plot(t - t[0], e, lw=1.2)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("error [cm]")
    ax.set_title(f"{title}: RMSE {np.sqrt(np.nanmean(e ** 2)):.2f} cm, max {np.nanmax(e):.2f} cm")
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_rgbd(path, rgb, depth, title=None) -> None:
    """Colour (H, W, 3) uint8 and depth (H, W) metres side by side (depth 0 shown black)."""
    fig = _figure(8, 3.2)
    a1, a2 = fig.subplots(1, 2)
    a1.imshow(rgb)
    d = np.ma.masked_less_equal(np.asarray(depth, float), 0)
    import matplotlib
    im = a2.imshow(d, cmap=matplotlib.colormaps["turbo"].with_extremes(bad="black"))
    fig.colorbar(im, ax=a2, label="depth [m]", fraction=0.04)
    for a, t in ((a1, "colour"), (a2, "depth")):
        a.set_title(t)
        a.axis("off")
    if title:
        fig.suptitle(title)
    _save(fig, path)
