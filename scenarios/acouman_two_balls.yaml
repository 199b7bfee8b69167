# AcouMan: two balls in opposite corners of the array swap corners. Their pressure points must stay
# 35 mm apart whatever the push directions, so the balls' centres keep 46 mm (+ 2 mm margin): in
# the 50 mm workspace they turn round each other on the way.
name: acouman_two_balls
description: "AcouMan: two floating balls cross to each other's corner in 6 s, 48 mm apart throughout."
platform: !AcouMan {}
balls:
  - start: [0.015, 0.015]
    goal: [0.055, 0.055]
  - start: [0.055, 0.055]
    goal: [0.015, 0.015]
duration: 7.0
plan:
  horizon: 6.0
  cost: force
  init: straight
  safety_margin: 0.002
