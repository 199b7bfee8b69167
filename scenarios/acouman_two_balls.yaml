# AcouMan: two balls on either side of the array swap sides. Their pressure points must stay 35 mm
# apart whatever the push directions, so the balls' centres keep 46 mm (+ 2 mm margin): in the
# 50 mm workspace they circle each other round the centre of the array.
name: acouman_two_balls
description: "AcouMan: two floating balls cross to each other's side in 6 s, 48 mm apart throughout."
platform: !AcouMan {}
balls:
  - start: [0.011, 0.035]
    goal: [0.059, 0.035]
  - start: [0.059, 0.035]
    goal: [0.011, 0.035]
duration: 7.0
plan:
  horizon: 6.0
  cost: force
  init: straight
  safety_margin: 0.002
