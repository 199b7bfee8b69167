# DEPMan: three particles on a circle of radius 0.35 mm around a round obstacle (radius 0.2 mm)
# each move to the next one's place (a rotation by 120 degrees): the straight lines between the
# places cross the obstacle, so RRT* finds the way around and the planner keeps the particles
# 50 um + margin apart and clear of it.
name: depman_three_particles
description: "DEPMan: three particles swap places around an obstacle in 4 s (RRT* seeded, force cost)."
platform: !DepMan {}
balls:
  - start: [0.00075, 0.0011]        # 90 degrees
    goal: [0.000447, 0.000575]      # 210 degrees
  - start: [0.000447, 0.000575]
    goal: [0.001053, 0.000575]      # 330 degrees
  - start: [0.001053, 0.000575]
    goal: [0.00075, 0.0011]
obstacles:
  - circle: {center: [0.00075, 0.00075], radius: 0.0002}
duration: 4.5
plan:
  horizon: 4.0
  cost: force
  init: rrt_star
  safety_margin: 0.00001
