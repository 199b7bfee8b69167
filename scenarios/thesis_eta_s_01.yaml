# Thesis 6.4 (fig. 6.8 a, tracking fig. 6.9): force-position dependence penalty, S-shaped path, eta = 0.1.
# The obstacle layout is not given in the thesis; two circles on alternate sides force an S.
name: thesis_eta_s_01
description: "Thesis 6.4, fig. 6.8 (a): S-shaped path among two circles, 1.8 s, current cost, eta = 0.1 (eq. 4.8)."
balls:
  - start: [0.0, 0.0875]
    goal: [0.175, 0.0875]
obstacles:
  - circle: {center: [0.0583, 0.06], radius: 0.03}
  - circle: {center: [0.1167, 0.115], radius: 0.03}
duration: 2.3
plan:
  horizon: 1.8
  cost: current
  force_derivative_weight: 0.1
  init: rrt_star
  seed: 0
  rrt_iterations: 2000
