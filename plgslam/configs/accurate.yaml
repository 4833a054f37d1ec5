# Accuracy over time: map every frame and take a keyframe every 2nd, at about 2.5 times the
# defaults' time. Synthetic single room (CPU, 320x240, 100 frames): ATE RMSE 0.90 cm, accuracy
# 2.27 cm against 2.16 and 4.69 cm with the defaults (seed 0). benchmarks/README.md has the runs.
mapping:
  every: 1
  keyframe_every: 2
