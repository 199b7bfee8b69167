# Thesis 6.3 (fig. 6.6, tracking fig. 6.7): minimum time for the simple task; the thesis found T = 440 ms.
name: thesis_min_time
description: "Thesis 6.3, fig. 6.6: minimum-time two-phase optimisation (Algorithm 2) of the 87.5 mm move along x; phase 1 on 40 knots, phase 2 on the 10 ms grid with the current cost (thesis: T = 440 ms)."
balls:
  - start: [0.025, 0.0875]
    goal: [0.1125, 0.0875]
duration: 1.0
plan:
  horizon: min
  cost: current
  init: straight
  phase1_knots: 40
