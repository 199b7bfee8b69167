# Thesis 6.1 (fig. 6.1, 6.3): one ball moved 87.5 mm along x in 1 s and stopped at the goal.
name: simple
description: "Thesis 6.1: one ball, 87.5 mm along x, 1 s horizon, stopping at the goal (current cost)."
balls:
  - start: [0.025, 0.0875]
    goal: [0.1125, 0.0875]
duration: 1.5
plan:
  horizon: 1.0
  cost: current
  init: straight
