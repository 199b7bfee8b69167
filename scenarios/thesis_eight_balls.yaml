# Thesis 6.5 (fig. 6.10-6.12): eight balls on the boundary swap with the ball on the opposite side.
# RRT* at the full 30 mm margin finds no 8-ball path within its iteration budget (fewer than 1 % of
# random joint configurations are valid); the planner then seeds with the straight lines bent
# sideways by 20 mm (every ball to the same side, which breaks the head-on symmetry), repairs the
# keep-out constraints at the full margin, solves on a 40 ms grid and repairs the 10 ms grid
# window by window (about 16 s here).
name: thesis_eight_balls
description: "Thesis 6.5, fig. 6.10-6.11: eight balls on the boundary (two per side) swap places with the opposite side, 2 s, force cost, r_eps = 30 mm, RRT* initialisation (sideways-detour fallback seed)."
balls:
  - {start: [0.05, 0.0], goal: [0.05, 0.175]}
  - {start: [0.125, 0.0], goal: [0.125, 0.175]}
  - {start: [0.05, 0.175], goal: [0.05, 0.0]}
  - {start: [0.125, 0.175], goal: [0.125, 0.0]}
  - {start: [0.0, 0.05], goal: [0.175, 0.05]}
  - {start: [0.0, 0.125], goal: [0.175, 0.125]}
  - {start: [0.175, 0.05], goal: [0.0, 0.05]}
  - {start: [0.175, 0.125], goal: [0.0, 0.125]}
duration: 2.5
plan:
  horizon: 2.0
  cost: force
  safety_margin: 0.03
  init: rrt_star
  seed: 0
  rrt_iterations: 20000
