# Thesis 6.2 (fig. 6.4, tracking fig. 6.5): the complex trajectory in environment 2 (see thesis_env2_rrt.yaml).
# The text says 1 s, the caption of fig. 6.4 says 2 s; 2 s is used (the S-shaped path is ~0.4 m long).
# The bars reach past the plate edges (the ball centre is confined to [-25, 200] mm): with bars ending at the
# outer coils the RRT* path squeezed round the bar end beyond the last coil column, where no coil can brake the
# ball towards the goal corner (the NLP was locally infeasible there, for CasADi/IPOPT too).
name: thesis_complex
description: "Thesis 6.2, fig. 6.4: complex trajectory in obstacle environment 2, corner (0, 0) to (0.175, 0.175), 2 s, current cost, RRT* initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - rectangle: {min: [-0.03, 0.04], max: [0.06, 0.055]}
  - rectangle: {min: [0.115, 0.12], max: [0.205, 0.135]}
duration: 2.5
plan:
  horizon: 2.0
  cost: current
  init: rrt_star
  seed: 0
  rrt_iterations: 2000
