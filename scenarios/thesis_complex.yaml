# Thesis 6.2 (fig. 6.4, tracking fig. 6.5): the complex trajectory in environment 2 (see thesis_env2_rrt.yaml).
# The text says 1 s, the caption of fig. 6.4 says 2 s; 2 s is used (the S-shaped path is ~0.4 m long).
name: thesis_complex
description: "Thesis 6.2, fig. 6.4: complex trajectory in obstacle environment 2, corner (0, 0) to (0.175, 0.175), 2 s, current cost, RRT* initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - rectangle: {min: [0.0, 0.04], max: [0.075, 0.055]}
  - rectangle: {min: [0.1, 0.12], max: [0.175, 0.135]}
duration: 2.5
plan:
  horizon: 2.0
  cost: current
  init: rrt_star
  seed: 0
  rrt_iterations: 2000
