# Thesis 4.3.2 (fig. 4.3 (c), table 4.1): obstacle environment 3, straight initialisation.
# The thesis does not list the environments; this one is invented: a square block on the diagonal (rectangle) and three circles,
# each leaving an 11-15 mm corridor (after the 15 mm clearance) to the block.
name: thesis_env3_straight
description: "Thesis fig. 4.3 / table 4.1, environment 3 (a square block on the diagonal (rectangle) and three circles): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, straight initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - rectangle: {min: [0.07, 0.07], max: [0.105, 0.105]}
  - circle: {center: [0.03, 0.145], radius: 0.012}
  - circle: {center: [0.145, 0.03], radius: 0.012}
  - circle: {center: [0.15, 0.13], radius: 0.01}
duration: 2.0
plan:
  horizon: 1.5
  cost: force
  init: straight
  seed: 0
  rrt_iterations: 2000
