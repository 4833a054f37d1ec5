# A first look at the synthetic scene in about a minute on a laptop CPU (make demo: 40 frames at
# 160x120): its preset (rendered depth) with fewer rays and samples than the defaults, 3 short
# final global BA rounds, and twice the default mapping iterations: the map is limited by its
# optimisation, and 30 iterations a mapped frame instead of 10 take a quarter off the mesh
# accuracy and the ATE (docs/benchmarks.md, "What limits mesh accuracy").
inherit_from: rendered_depth.yaml
render:
  n_stratified: 16
  n_surface: 6
tracking:
  pixels: 300
mapping:
  iters: 30
  pixels: 600
  first_iters: 30
submaps:
  init_iters: 30
global_ba:
  iters: 10
  pixels: 600
  final_rounds: 3
