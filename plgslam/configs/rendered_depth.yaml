# For rendered, noise-free depth (Replica, the synthetic scene; chosen for them by default): the dense
# odometry's pose is kept as it is, and the bundle adjustments optimise the maps alone. On exact depth the
# odometry drifts by a fraction of a millimetre over a hundred frames, while the rendering-loss refinement
# and the bundle adjustments' pose updates, Adam steps on rays drawn anew each iteration, each move the
# poses by millimetres (docs/benchmarks.md, "Pose updates on rendered depth").
tracking:
  refine_iters: 0
mapping:
  optimize_poses: false
global_ba:
  optimize_poses: false
