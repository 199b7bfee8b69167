# The nominal simulated closed loop (the default of `magman sim`).
# trajectory source -> LQR tracker -> QP allocator -> coil force field -> ball plant
#   -> position sensor -> filtered-derivative estimator -> LQR tracker
kind: simulation
control_period_s: 0.01
sensor:
  noise_std_m: 0.0
  delay_steps: 0
estimator:
  kind: filtered_derivative
  time_constant_s: 0.02
tracker:
  # Thesis eq. 5.6, in units of mm (position), cm/s (velocity), cN (force).
  q: [2.0, 3.0, 2.0, 3.0]
  r: [2.0, 2.0]
  position_unit_m: 0.001
  velocity_unit_mps: 0.01
  force_unit_n: 0.01
allocator:
  regularization: 1.0e-6
  neighbourhood_radius_m: 0.06
visualization:
  meshcat: true
  frames_per_second: 50.0
