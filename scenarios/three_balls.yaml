# Three balls crossing the plate side by side, one around a circular obstacle's edge.
name: three_balls
description: "Three balls moved 100 mm in parallel lanes in 1.5 s (foundation multi-ball demo)."
balls:
  - start: [0.0375, 0.0375]
    goal: [0.1375, 0.0375]
  - start: [0.0375, 0.0875]
    goal: [0.1375, 0.0875]
  - start: [0.0375, 0.1375]
    goal: [0.1375, 0.1375]
obstacles:
  - circle: {center: [0.0875, 0.1875], radius: 0.012}
duration: 2.0
plan:
  horizon: 1.5
  cost: current
  init: straight
  safety_margin: 0.005
