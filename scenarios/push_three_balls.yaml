# Three balls following each other along one lane, 45 mm apart; at 0.5 s the middle one is
# pushed back (0.011 N s, 0.24 m/s) towards the one behind it.  Without replanning the
# tracker stops the pushed ball but the ball behind keeps to its plan and runs into it;
# with replanning the loop plans again from where the push left the balls, and the one
# behind brakes.  (The 0.1 s lead leaves little room: from 0.012 N s no plan from the
# start 0.1 s after the push keeps them apart.)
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
