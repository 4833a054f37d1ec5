# For real depth sensors (Kinect, RealSense: TUM RGB-D, ScanNet, 7-Scenes, Azure; chosen for them by default):
# the dense odometry's pose is kept as it is (no rendering-loss refinement); where it falls back,
# rendering-only tracking runs 40 iterations on the colour and depth terms (the SDF terms bias it on noisy depth).
# Each frame is mapped before the next is tracked, also on a GPU: the odometry then starts from poses the
# bundle adjustments have refined, and a thread of its own would save only the ~10 ms it tracks a frame in.
mode: sequential
tracking:
  refine_iters: 0
  iters: 40
  use_sdf_losses: false
