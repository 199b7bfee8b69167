# Thesis 6.4 (fig. 6.8 a, tracking fig. 6.9): force-position dependence penalty, S-shaped path, eta = 0.1.
# The task and the obstacles are those of thesis_eta_s_0.yaml; only eta differs.
base: thesis_eta_s_0.yaml
name: thesis_eta_s_01
description: "Thesis 6.4, fig. 6.8 (a): S-shaped path among two circles, 1.8 s, current cost, eta = 0.1 (eq. 4.8)."
plan:
  force_derivative_weight: 0.1
