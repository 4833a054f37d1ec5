"""SIFT correspondences between keyframes (OpenCV) for the reprojection term of the BA.

Matches pass Lowe's ratio test and a RANSAC PnP check (3D points from the depth of the first
keyframe, pixels of the second), so only geometrically consistent pairs enter the loss.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch


@dataclass
class SiftFeatures:
    uv: np.ndarray        #: (M, 2) float32 pixel coordinates
    desc: np.ndarray      #: (M, 128) float32 descriptors
    depth: np.ndarray     #: (M,) float32 depth at the keypoints (0 = missing)


def sift_features(rgb_u8: np.ndarray, depth: np.ndarray, n: int = 500) -> SiftFeatures:
    """SIFT keypoints of an (H, W, 3) uint8 image with the depth (H, W) under each one."""
    gray = cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2GRAY)
    kps, desc = cv2.SIFT_create(nfeatures=n).detectAndCompute(gray, None)
    if desc is None or not kps:
        return SiftFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))
    uv = np.array([k.pt for k in kps], np.float32)
    ij = np.round(uv).astype(int)
    ij[:, 0] = ij[:, 0].clip(0, depth.shape[1] - 1)
    ij[:, 1] = ij[:, 1].clip(0, depth.shape[0] - 1)
    return SiftFeatures(uv, desc.astype(np.float32), depth[ij[:, 1], ij[:, 0]].astype(np.float32))


def match_pair(a: SiftFeatures, b: SiftFeatures, K: np.ndarray, ratio: float = 0.75,
               min_inliers: int = 12, reproj_px: float = 3.0):
    """Consistent matches from keyframe a to b: (points (m, 3) in camera a, uv (m, 2) in b),
    or None when too few survive."""
    ok_a = a.depth > 0
    if ok_a.sum() < min_inliers or len(b.uv) < min_inliers:
        return None
    da, ia = a.desc[ok_a], np.nonzero(ok_a)[0]
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, b.desc, k=2)
    good = [(ia[m.queryIdx], m.trainIdx) for m, *rest in pairs if rest and m.distance < ratio * rest[0].distance]
    if len(good) < min_inliers:
        return None
    qa, qb = np.array(good).T
    uv_a, z = a.uv[qa], a.depth[qa]
    P = np.stack([(uv_a[:, 0] - K[0, 2]) / K[0, 0] * z, (uv_a[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    uv_b = b.uv[qb]
    found, _, _, inl = cv2.solvePnPRansac(P.astype(np.float64), uv_b.astype(np.float64), K, None,
                                          reprojectionError=reproj_px, iterationsCount=100)
    if not found or inl is None or len(inl) < min_inliers:
        return None
    inl = inl[:, 0]
    return torch.from_numpy(P[inl]).float(), torch.from_numpy(uv_b[inl]).float()
