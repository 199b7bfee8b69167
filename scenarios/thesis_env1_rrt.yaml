# Thesis 4.3.2 (fig. 4.3 (a), table 4.1): obstacle environment 1, rrt_star initialisation.
# The thesis does not list the environments; this one is invented: circles only: a large one on the diagonal and two small ones off it,
# each leaving a 14 mm corridor (after the 15 mm clearance) to the large one.
name: thesis_env1_rrt
description: "Thesis fig. 4.3 / table 4.1, environment 1 (circles only: a large one on the diagonal and two small ones off it): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, rrt_star initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - circle: {center: [0.0875, 0.0875], radius: 0.025}
  - circle: {center: [0.03, 0.145], radius: 0.012}
  - circle: {center: [0.145, 0.03], radius: 0.012}
duration: 2.0
plan:
  horizon: 1.5
  cost: force
  init: rrt_star
  seed: 0
  rrt_iterations: 2000
