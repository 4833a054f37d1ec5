"""Evaluation: ATE, RPE, depth L1, mesh accuracy/completion, result files and plots."""
from .ate import ate, umeyama
from .depth import depth_l1_cm
from .io import load_trajectory_tum, save_mesh_ply, save_metrics_json, save_trajectory_tum
from .mesh import frustum_mask, mesh_metrics, mesh_metrics_both, nearest_distances, observed_mask, point_metrics
from .rpe import rpe
from .plots import plot_errors, plot_rgbd, plot_trajectory

__all__ = ["ate", "rpe", "umeyama", "depth_l1_cm", "mesh_metrics", "mesh_metrics_both", "point_metrics", "frustum_mask",
           "observed_mask", "nearest_distances", "save_trajectory_tum", "load_trajectory_tum", "save_metrics_json", "save_mesh_ply", "plot_trajectory",
           "plot_errors", "plot_rgbd"]
