# A scenario file no one tuned the trainer for: four drones, six obstacles anywhere in a
# 9 x 9 m arena, two of each Crazyflie model. Any field left out takes its default
# (`safeswarm scenario show static` lists them all).
name: six-obstacles
arena:
  size: [9.0, 9.0]
drones:
  count: 4
  models: [cf2x_L250, cf2x_T350, cf2x_L250, cf2x_T350]
  start_distance: [2.0, 3.5]
  start_height: [1.0, 1.6]
  mass_jitter: 0.05
obstacles:
  cylinders: 4
  boxes: 2
  radius: [0.1, 0.25]
  half_size: [0.1, 0.25]
  placement: uniform
