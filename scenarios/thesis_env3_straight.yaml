# Thesis 4.3.2 (fig. 4.3 (c), table 4.1): obstacle environment 3, straight initialisation.
# The task and the environment are those of thesis_env3_rrt.yaml; only the initial guess differs.
base: thesis_env3_rrt.yaml
name: thesis_env3_straight
description: "Thesis fig. 4.3 / table 4.1, environment 3 (a square block on the diagonal (rectangle) and three circles): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, straight initialisation."
plan:
  init: straight
