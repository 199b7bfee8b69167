# Thesis 6.1 (fig. 6.1 a/b, force-cost curves; tracking fig. 6.3).
# The task is that of thesis_simple_current.yaml; only the cost differs.
base: thesis_simple_current.yaml
name: thesis_simple_force
description: "Thesis 6.1, fig. 6.1: one ball moved 87.5 mm along x in 1 s and stopped, force cost (eq. 4.4), straight initial guess."
plan:
  cost: force
