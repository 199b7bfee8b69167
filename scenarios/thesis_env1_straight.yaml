# Thesis 4.3.2 (fig. 4.3 (a), table 4.1): obstacle environment 1, straight initialisation.
# The task and the environment are those of thesis_env1_rrt.yaml; only the initial guess differs.
base: thesis_env1_rrt.yaml
name: thesis_env1_straight
description: "Thesis fig. 4.3 / table 4.1, environment 1 (circles only: a large one on the diagonal and two small ones off it): corner coil (0, 0) to the opposite corner coil (0.175, 0.175), 1.5 s, force cost, straight initialisation."
plan:
  init: straight
