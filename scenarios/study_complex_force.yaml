# Study variant of thesis 6.2 (fig. 6.4-6.5): the complex trajectory with the force cost
# (thesis_complex.yaml has the current cost; the thesis tracked both and saw the force cost overshoot).
base: thesis_complex.yaml
name: study_complex_force
description: "Thesis 6.2, fig. 6.4: complex trajectory in obstacle environment 2, corner (0, 0) to (0.175, 0.175), 2 s, force cost, RRT* initialisation."
plan:
  cost: force
