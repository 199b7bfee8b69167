# Thesis 6.2 (fig. 6.4, tracking fig. 6.5): the complex trajectory in environment 2 (the task and the
# obstacles of thesis_env2_rrt.yaml), with a longer horizon and the current cost.
# The text says 1 s, the caption of fig. 6.4 says 2 s; 2 s is used (the S-shaped path is ~0.4 m long).
base: thesis_env2_rrt.yaml
name: thesis_complex
description: "Thesis 6.2, fig. 6.4: complex trajectory in obstacle environment 2, corner (0, 0) to (0.175, 0.175), 2 s, current cost, RRT* initialisation."
duration: 2.5
plan:
  horizon: 2.0
  cost: current
