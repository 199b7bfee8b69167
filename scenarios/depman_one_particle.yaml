# DEPMan (platforms.md 2): one dielectric microparticle (radius 25 um, 100 um above a 16 x 16
# electrode array at 100 um pitch, 20 V) moved 0.86 mm diagonally in 3 s by the electrodes'
# phases. Overdamped: x' = mu F, mu = 5.4426e5 m/(N s), forces of ~0.5 nN. Lengths in metres.
name: depman_one_particle
description: "DEPMan: one particle 0.86 mm across the electrode array in 3 s (force cost, phases per knot)."
platform: !DepMan {}
balls:
  - start: [0.0004, 0.0004]
    goal: [0.0011, 0.0009]
duration: 3.5
plan:
  horizon: 3.0
  cost: force
  init: straight
  safety_margin: 0.00001
