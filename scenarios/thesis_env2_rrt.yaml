# Thesis 4.3.2 (fig. 4.3 (b), table 4.1): obstacle environment 2, rrt_star initialisation.
# The thesis does not list the environments; this one is invented: two bars (rectangles) across the diagonal from opposite sides forcing an S-shaped path of about 0.3 m, within the ~0.1 N force limits in 1.5 s.
# The bars reach past the plate edges (the ball centre is confined to [-25, 200] mm): with bars ending at the
# outer coils the RRT* path squeezed round the bar end beyond the last coil column, where no coil can brake the
# ball towards the goal corner (the NLP was locally infeasible there, for CasADi/IPOPT too).
name: thesis_env2_rrt
description: "Thesis fig. 4.3 / table 4.1, environment 2 (two bars (rectangles) across the diagonal from opposite sides forcing an S-shaped path of about 0.3 m, within the ~0.1 N force limits in 1.5 s): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, rrt_star initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - rectangle: {min: [-0.03, 0.04], max: [0.06, 0.055]}
  - rectangle: {min: [0.115, 0.12], max: [0.205, 0.135]}
duration: 2.0
plan:
  horizon: 1.5
  cost: force
  init: rrt_star
  seed: 0
  rrt_iterations: 2000
