# Study variant of thesis 6.2 (fig. 6.4-6.5): the complex trajectory with the force cost
# (thesis_complex.yaml has the current cost; the thesis tracked both and saw the force cost overshoot).
name: study_complex_force
description: "Thesis 6.2, fig. 6.4: complex trajectory in obstacle environment 2, corner (0, 0) to (0.175, 0.175), 2 s, force cost, RRT* initialisation."
balls:
  - start: [0.0, 0.0]
    goal: [0.175, 0.175]
obstacles:
  - rectangle: {min: [-0.03, 0.04], max: [0.06, 0.055]}
  - rectangle: {min: [0.115, 0.12], max: [0.205, 0.135]}
duration: 2.5
plan:
  horizon: 2.0
  cost: force
  init: rrt_star
  seed: 0
  rrt_iterations: 2000
