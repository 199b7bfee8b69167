# Two balls crossing at right angles: ball 1 along y passes the crossing first, ball 0 along x
# follows it through.  Ball 1 is held for 0.5 s just before the crossing: without replanning
# ball 0 keeps to its plan and runs into it; with replanning it is planned around the held ball.
# Measured (min distance between centres, < 20 mm is contact; final error):
#   systems/simulation.yaml 8.6 mm, simulation_replan.yaml 28.0 mm;
#   realistic.yaml seeds 0/1/2 1.1/0.9/1.8 mm, realistic_replan.yaml 29.2/22.0/28.5 mm; goals
#   within 0.4 mm (magman_drake/bench/replan.py recovery_rows).
name: hold_crossing
description: "Two balls crossing at right angles; the first through the crossing is held there for 0.5 s."
balls:
  - start: [0.0375, 0.0875]
    goal: [0.1375, 0.0875]
  - start: [0.0875, 0.0125]
    goal: [0.0875, 0.1625]
duration: 3.0
plan:
  horizon: 1.5
  cost: current
  init: straight
  safety_margin: 0.005
disturbances:
  - {time_s: 0.55, ball: 1, hold_s: 0.5}
