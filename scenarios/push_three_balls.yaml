# Three balls following each other along one lane, 45 mm apart; at 0.5 s the middle one is
# pushed back (0.011 N s, 0.24 m/s) towards the one behind it.  Without replanning the
# tracker stops the pushed ball but the ball behind keeps to its plan and runs into it;
# with replanning the loop first brakes the pair the push drives together (both held at rest
# where measured), then plans to the goals from where they stopped.  Measured (min distance
# between centres, < 20 mm is contact; magman_drake/bench/replan.py recovery_rows):
#   nominal loop: 12.9 mm without replanning, 33.1 mm with (goals within 0.4 mm).
#   realistic plant, seeds 0/1/2: 2.4/0.3/4.6 mm without, 25.1/22.0/21.4 mm with.
name: push_three_balls
description: "Three balls in one lane; the middle one is pushed back towards the one behind it at 0.5 s."
balls:
  - start: [0.025, 0.0875]
    goal: [0.075, 0.0875]
  - start: [0.070, 0.0875]
    goal: [0.120, 0.0875]
  - start: [0.115, 0.0875]
    goal: [0.165, 0.0875]
duration: 2.5
plan:
  horizon: 1.2
  cost: current
  init: straight
  safety_margin: 0.005
disturbances:
  - {time_s: 0.5, ball: 1, impulse_n_s: [-0.011, 0.0]}
