"""Absolute trajectory error (ATE) with Horn / Umeyama alignment of camera positions."""
from __future__ import annotations

import numpy as np

__all__ = ["ate", "umeyama"]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares similarity ``dst ~ s R src + t`` for points (N, 3); returns (T (4, 4), s).

    T's rotation block is ``s R`` when ``with_scale``; at least 1 point (3 non-collinear for a
    unique rotation; degenerate sets still give a valid rotation).
    """
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T, s


def ate(est_poses, gt_poses, align: str = "se3") -> dict:
    """ATE between estimated and ground-truth T_wc (N, 4, 4) (or positions (N, 3)).

    ``align``: 'se3' (rotation + translation, Horn), 'sim3' (plus scale) or 'none'. Frames
    whose estimate or GT is not finite are left out (their ``errors_cm`` entry is NaN).
    Returns rmse_cm, mean_cm, median_cm, max_cm, errors_cm (N,), transform (4, 4) mapping
    estimated positions onto GT, scale, n_valid.

    .. math:: e_i = \\lVert p^{gt}_i - (s R p^{est}_i + t) \\rVert, \\quad
              \\mathrm{RMSE} = \\sqrt{\\tfrac{1}{N}\\textstyle\\sum_i e_i^2}
    """
    p_est, p_gt = _positions(est_poses), _positions(gt_poses)
    if p_est.shape != p_gt.shape:
        raise ValueError(f"est has {len(p_est)} poses but gt has {len(p_gt)}")
    if align not in ("se3", "sim3", "none"):
        raise ValueError(f"align must be 'se3', 'sim3' or 'none', got {align!r}")
    ok = np.isfinite(p_est).all(1) & np.isfinite(p_gt).all(1)
    if not ok.any():
        raise ValueError("no frame has both a finite estimate and a finite ground-truth pose")
    T, s = (np.eye(4), 1.0) if align == "none" else umeyama(p_est[ok], p_gt[ok], align == "sim3")
    err = np.full(len(p_est), np.nan)
    err[ok] = np.linalg.norm(p_est[ok] @ T[:3, :3].T + T[:3, 3] - p_gt[ok], axis=1) * 100.0
    e = err[ok]
    return dict(rmse_cm=float(np.sqrt(np.mean(e ** 2))), mean_cm=float(e.mean()), median_cm=float(np.median(e)),
                max_cm=float(e.max()), errors_cm=err, transform=T, scale=s, n_valid=int(ok.sum()))


def _positions(poses) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim == 3 and p.shape[1:] == (4, 4):
        return p[:, :3, 3]
    if p.ndim == 2 and p.shape[1] == 3:
        return p
    raise ValueError(f"poses must be (N, 4, 4) or (N, 3), got {p.shape}")
