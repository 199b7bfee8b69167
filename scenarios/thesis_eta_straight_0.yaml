# Thesis 6.4 (fig. 6.8 b): force-position dependence penalty, near-straight path without obstacles, eta = 0.
name: thesis_eta_straight_0
description: "Thesis 6.4, fig. 6.8 (b): near-straight path without obstacles, 1.8 s, current cost, eta = 0 (eq. 4.8)."
balls:
  - start: [0.0, 0.0625]
    goal: [0.175, 0.0625]
duration: 2.3
plan:
  horizon: 1.8
  cost: current
  force_derivative_weight: 0
  init: straight
