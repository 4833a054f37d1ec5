"""Relative pose error (RPE): the error of the motion between frames ``delta`` apart."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["rpe"]


def rpe(est_poses, gt_poses, delta: int = 1) -> dict:
    """RPE of estimated against ground-truth T_wc (N, 4, 4) over frame pairs ``delta`` apart.

    For each pair (i, i + delta) with finite poses, the error is
    ``E = (G_i^-1 G_j)^-1 (P_i^-1 P_j)``: its translation (cm) and rotation angle (degrees).
    Independent of the world frame, so no alignment. Returns trans_rmse_cm, trans_mean_cm,
    rot_rmse_deg, rot_mean_deg, pairs, delta.

    .. math:: E_i = (G_i^{-1} G_{i+\\Delta})^{-1} (P_i^{-1} P_{i+\\Delta})
    """
    P, G = np.asarray(est_poses, dtype=np.float64), np.asarray(gt_poses, dtype=np.float64)
    if P.shape != G.shape or P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"est and gt must both be (N, 4, 4), got {P.shape} and {G.shape}")
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    ok = np.isfinite(P).all((1, 2)) & np.isfinite(G).all((1, 2))
    i = np.flatnonzero(ok[:-delta] & ok[delta:]) if len(P) > delta else np.zeros(0, int)
    if len(i) == 0:
        raise ValueError(f"no pair of frames {delta} apart with finite estimated and ground-truth poses")
    rel = lambda T: np.linalg.inv(T[i]) @ T[i + delta]          # noqa: E731
    E = np.linalg.inv(rel(G)) @ rel(P)
    t = np.linalg.norm(E[:, :3, 3], axis=1) * 100.0
    r = np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude())
    return dict(trans_rmse_cm=float(np.sqrt(np.mean(t ** 2))), trans_mean_cm=float(t.mean()),
                rot_rmse_deg=float(np.sqrt(np.mean(r ** 2))), rot_mean_deg=float(r.mean()),
                pairs=int(len(i)), delta=int(delta))
