# AcouMan in simulation (platforms.md 3): trajectory source -> LQR tracker (x'' = -1.9286 x' + 4347.8 F)
# -> model A (a pressure point 1.5 mm behind each ball) and the 64 transducers' phases -> model A's
# push -> position sensor (0.2 mm noise, 80 ms late) -> delay-compensating estimator -> tracker.
kind: simulation
platform: !AcouMan {}
substeps: 4
sensor:
  noise_std_m: 2.0e-4
  seed: 0
estimator:
  force_std: 0.05
  disturbance_std: 0.01
tracker:
  # per axis: a position error of 1 mm, a velocity error of 1 mm/s, a force correction as large
  # as the 13.7 uN disc
  q_position: 1.0
  q_velocity: 1.0
  r_force: 100.0
visualization:
  meshcat: true
  frames_per_second: 50.0
