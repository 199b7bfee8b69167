# Thesis 6.4 (fig. 6.8 b): force-position dependence penalty, near-straight path without obstacles, eta = 0.1.
# The task is that of thesis_eta_straight_0.yaml; only eta differs.
base: thesis_eta_straight_0.yaml
name: thesis_eta_straight_01
description: "Thesis 6.4, fig. 6.8 (b): near-straight path without obstacles, 1.8 s, current cost, eta = 0.1 (eq. 4.8)."
plan:
  force_derivative_weight: 0.1
