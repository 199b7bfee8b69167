# Thesis 4.3.2 (fig. 4.3 (b), table 4.1): obstacle environment 2, straight initialisation.
# The thesis does not list the environments; this one is invented: two walls (rectangles) from opposite sides forcing an S-shaped path.
name: thesis_env2_straight
description: "Thesis fig. 4.3 / table 4.1, environment 2 (two walls (rectangles) from opposite sides forcing an S-shaped path): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, straight initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - rectangle: {min: [-0.025, 0.05], max: [0.11, 0.065]}
  - rectangle: {min: [0.065, 0.115], max: [0.2, 0.13]}
duration: 2.0
plan:
  horizon: 1.5
  cost: force
  init: straight
  seed: 0
  rrt_time_s: 1.0
