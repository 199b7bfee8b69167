# Three balls following each other along one lane, 45 mm apart; at 0.5 s the middle one is
# pushed back (0.011 N s, 0.24 m/s) towards the one behind it.  Without replanning the
# tracker stops the pushed ball but the ball behind keeps to its plan and runs into it;
# with replanning the loop plans again from where the push left the balls, and the one
# behind brakes.  Measured (min distance between centres, < 20 mm is contact):
#   nominal loop: 11.6 mm without replanning, 21.1 mm with (final error 0.03 mm); the tracker
#   alone keeps them apart up to 0.010 N s (28.7 mm); from 0.012 N s no plan from the start
#   0.1 s after the push keeps them apart (the planner finds none).
#   realistic plant, seeds 0/1/2: 2.4/0.3/4.6 mm without, not recovered with (worst 0.3 mm):
#   the replan from 0.1 s after the push is left with no margin (0-0.5 mm, or none feasible)
#   for the 10 % weaker, spread coil forces.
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
