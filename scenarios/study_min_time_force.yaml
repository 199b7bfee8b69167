# Study variant of thesis 6.3 (fig. 6.6-6.7): minimum time for the simple task with the force cost in phase 2
# (the thesis tracked both second-phase costs; thesis_min_time.yaml has the current cost).
base: thesis_min_time.yaml
name: study_min_time_force
description: "Thesis 6.3, fig. 6.6: minimum-time two-phase optimisation of the 87.5 mm move along x, phase 2 with the force cost."
plan:
  cost: force
