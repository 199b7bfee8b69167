# Thesis 4.3.2 (fig. 4.3 (b), table 4.1): obstacle environment 2, straight initialisation.
# The task and the environment are those of thesis_env2_rrt.yaml; only the initial guess differs.
base: thesis_env2_rrt.yaml
name: thesis_env2_straight
description: "Thesis fig. 4.3 / table 4.1, environment 2 (two bars (rectangles) across the diagonal from opposite sides forcing an S-shaped path of about 0.3 m, within the ~0.1 N force limits in 1.5 s): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, straight initialisation."
plan:
  init: straight
