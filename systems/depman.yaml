# DEPMan in simulation (platforms.md 2): trajectory source -> LQR tracker (x' = mu F per particle)
# -> phase allocator (Levenberg-Marquardt, warm-started every 40 ms) -> DEP force of the phases at
# the particles -> position sensor (1 um noise) -> estimator -> tracker. Simulation only.
kind: simulation
platform: !DepMan {}
substeps: 4
sensor:
  noise_std_m: 1.0e-6
  seed: 0
estimator:
  force_std: 0.05
  disturbance_std: 0.01
tracker:
  # per axis: a position error of 1 um, a force correction as large as the 0.9 nN disc
  q_position: 1.0
  q_velocity: 0.0
  r_force: 100.0
visualization:
  meshcat: true
  frames_per_second: 25.0
