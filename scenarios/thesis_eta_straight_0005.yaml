# Thesis 6.4 (fig. 6.8 b): force-position dependence penalty, near-straight path without obstacles, eta = 0.005.
# The task is that of thesis_eta_straight_0.yaml; only eta differs.
base: thesis_eta_straight_0.yaml
name: thesis_eta_straight_0005
description: "Thesis 6.4, fig. 6.8 (b): near-straight path without obstacles, 1.8 s, current cost, eta = 0.005 (eq. 4.8)."
plan:
  force_derivative_weight: 0.005
