# Three balls crossing side by side; at 0.6 s the middle ball is pushed towards the lower one.
# Without replanning the tracker pulls it back along a path through its neighbour's lane;
# with systems/simulation_replan.yaml the loop plans again from where the push left it.
# The push (0.28 m/s) is beyond recovery: the coils' typical 14 mN need ~0.9 s and ~130 mm
# to stop the ball, and the replans from 0.1 s after it are infeasible for the force model
# or start from touching balls (centres 6.0 mm apart without replanning, 2.5 mm with).
# Measured on the nominal loop: up to 0.0115 N s the tracker alone stops the ball in time
# (21.8 mm between centres), from 0.0118 N s no replan does better.
base: three_balls.yaml
name: push_three_balls
description: "Three balls in parallel lanes; the middle one is pushed towards its neighbour at 0.6 s."
duration: 2.5
disturbances:
  - {time_s: 0.6, ball: 1, impulse_n_s: [0.0, -0.013]}
