# For real depth sensors (Kinect, RealSense: TUM RGB-D, ScanNet, 7-Scenes, Azure; chosen for them by default):
# the dense odometry's pose is kept as it is (no rendering-loss refinement); where it falls back,
# rendering-only tracking runs 40 iterations on the colour and depth terms (the SDF terms bias it on noisy depth).
tracking:
  refine_iters: 0
  iters: 40
  use_sdf_losses: false
