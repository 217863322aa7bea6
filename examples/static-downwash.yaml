# `static` with downwash on (ground effect off): which of the two aerodynamic effects (world.aero) costs what
# (docs/results.md, "Aerodynamics at landing").
name: static-downwash
arena:
  size:
  - 8.0
  - 8.0
  ceiling: 3.0
drones:
  count: 4
  models:
  - cf2x_L250
  dynamics: first_principles
  radius: 0.06
  height: 0.025
  start_distance:
  - 2.5
  - 3.5
  start_height:
  - 1.0
  - 1.5
  mass_jitter: 0.05
  min_start_separation: 0.5
  starts: []
pads:
  count: null
  radius: 0.15
  height: 0.1
  motion:
  - static
  speed:
  - 0.0
  - 0.0
  amplitude:
  - 0.5
  - 0.8
  min_separation: 0.6
  positions: []
obstacles:
  cylinders: 2
  boxes: 1
  radius:
  - 0.15
  - 0.3
  half_size:
  - 0.15
  - 0.3
  height:
  - 1.8
  - 2.5
  placement: between
  clearance: 0.3
  fixed_cylinders: []
  fixed_boxes: []
pedestrians:
  count: 0
  radius: 0.3
  height: 1.75
  preferred_speed:
  - 0.8
  - 1.2
  relaxation_time: 1.0
  repulsion_strength: 2.0
  repulsion_range: 0.3
  goal_tolerance: 0.3
  goal_timeout: 15.0
reward:
  lam: 0.02
  eps: 0.1
  collision_penalty: -10.0
  edge_penalty: -0.05
  gamma: -0.01
  landing_bonus: 50.0
  precision_bonus: 50.0
  precision_scale: 0.05
  progress: 0.0
  approach_slope: 1.0
  approach_height: 0.8
  proximity_penalty: 0.0
  proximity_range: 0.4
landing:
  touchdown_speed: 0.5
  tolerance: 0.005
sensing:
  k_obstacles: 4
  k_drones: 3
  observation_noise:
  - 0.0
  - 0.0
  action_latency:
  - 0
  - 0
aerodynamics:
  ground_effect: false
  downwash: true
policy_hz: 25
physics_hz: 250
time_limit: 30.0
max_speed: 1.0
