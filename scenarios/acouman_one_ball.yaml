# AcouMan (platforms.md 3): a 4 mm floating ball pushed by a pressure point 1.5 mm behind it, made
# by an 8 x 8 array of 40 kHz transducers at 10 mm pitch; x'' = -1.9286 x' + 4347.8 F, |F| <= 13.7 uN,
# the position measured 80 ms late. 49.5 mm diagonally in 5 s. Lengths in metres.
name: acouman_one_ball
description: "AcouMan: one floating ball 49.5 mm across the transducer array in 5 s (force cost)."
platform: !AcouMan {}
balls:
  - start: [0.015, 0.020]
    goal: [0.050, 0.055]
duration: 6.0
plan:
  horizon: 5.0
  cost: force
  init: straight
  safety_margin: 0.002
