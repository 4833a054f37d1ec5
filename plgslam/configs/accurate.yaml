# Accuracy over time: map every frame and take a keyframe every 2nd, at about 2.5 times the
# defaults' time. Synthetic single room (CPU, 320x240, 100 frames), seeds 0 / 1 / 2: ATE RMSE
# 0.90 / 0.83 / 0.81 cm and accuracy 2.27 / 2.67 / 2.31 cm; the defaults give 2.16 / 2.27 and
# 4.69 / 4.67 cm at seeds 0 / 1.
mapping:
  every: 1
  keyframe_every: 2
