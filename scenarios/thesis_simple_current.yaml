# Thesis 6.1 (fig. 6.1 a/b, current-cost curves; tracking fig. 6.3).
name: thesis_simple_current
description: "Thesis 6.1, fig. 6.1: one ball moved 87.5 mm along x in 1 s and stopped, current cost (eq. 4.6), straight initial guess."
balls:
  - start: [0.025, 0.0875]
    goal: [0.1125, 0.0875]
duration: 1.5
plan:
  horizon: 1.0
  cost: current
  init: straight
