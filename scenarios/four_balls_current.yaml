# Four balls cross the plate corner to corner around a central obstacle with the current cost:
# the multi-ball current-cost task (coarse 50 ms grid, windowed repair, then the whole 10 ms grid
# refined with the per-knot minimum-current allocation).
name: four_balls_current
description: "Four balls corner to corner (each to the opposite corner) around a central 15 mm obstacle, 2.5 s, current cost, r_eps = 8 mm, RRT* initialisation."
balls:
  - {start: [0.0, 0.0], goal: [0.175, 0.175]}
  - {start: [0.175, 0.175], goal: [0.0, 0.0]}
  - {start: [0.175, 0.0], goal: [0.0, 0.175]}
  - {start: [0.0, 0.175], goal: [0.175, 0.0]}
obstacles:
  - circle: {center: [0.0875, 0.0875], radius: 0.015}
duration: 3.0
plan:
  horizon: 2.5
  cost: current
  safety_margin: 0.008
  init: rrt_star
  seed: 0
  rrt_iterations: 5000
