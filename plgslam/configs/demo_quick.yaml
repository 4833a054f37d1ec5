# A first look in about a minute on a laptop CPU (make demo: 40 frames at 80x60): fewer
# iterations and rays than the defaults, a coarser mesh, 3 final global BA rounds.
tracking:
  pixels: 600
mapping:
  iters: 10
  pixels: 1200
  first_iters: 60
submaps:
  init_iters: 60
global_ba:
  iters: 10
  final_rounds: 3
mesh:
  voxel: 0.05
