"""Warp dense RGB-D odometry normal equations (see :mod:`plgslam.kernels.warp.odometry`).

A solver step, not a loss: no autograd (the result carries no gradient)."""
from __future__ import annotations

import torch

from ...kernels.warp import odometry as K


@torch.no_grad()
def odometry_normal_equations(*args) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.odometry.odometry_normal_equations`."""
    return K.normal_equations(*args)


@torch.no_grad()
def odometry_pose_update(packed: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.odometry.odometry_pose_update`."""
    return K.pose_update(packed, T)


@torch.no_grad()
def odometry_residual_histogram(*args) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.odometry.odometry_residual_histogram`."""
    return K.residual_histogram(*args)


@torch.no_grad()
def odometry_noise_scales(*args) -> torch.Tensor:
    """Same contract as :func:`plgslam.kernels.reference.odometry.odometry_noise_scales`."""
    return K.noise_scales(*args)
