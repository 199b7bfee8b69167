name: xylophone_mary
description: >
  Thesis 7.1 (future work): one ball plays "Mary had a little lamb" on eight bars
  (C5-C6) standing beyond the plate's top edge (y = 200 mm).  Notes 1.3 s apart: one ball
  needs about 0.85 s to strike, return to rest and strike again.
balls:
  - start: [0.05, 0.16]
    goal: [0.05, 0.16]
xylophone: &xylophone
  edge: y_max
  bar_width_m: 0.022
  bar_depth_m: 0.03
  restitution: 0.6
  speed_range_mps: [0.06, 0.18]
  rest_depth_m: 0.04
  bars:
    - {pitch: C5, at: 0.0}
    - {pitch: D5, at: 0.025}
    - {pitch: E5, at: 0.05}
    - {pitch: F5, at: 0.075}
    - {pitch: G5, at: 0.1}
    - {pitch: A5, at: 0.125}
    - {pitch: B5, at: 0.15}
    - {pitch: C6, at: 0.175}
song:
  name: Mary had a little lamb
  tempo_scale: 1.3   # onsets below x 1.3: 1.3 s per note
  notes:          # [pitch, onset s, loudness]
    - [E5, 0.0, 0.8]
    - [D5, 1.0, 0.5]
    - [C5, 2.0, 0.5]
    - [D5, 3.0, 0.5]
    - [E5, 4.0, 0.8]
    - [E5, 5.0, 0.6]
    - [E5, 6.0, 1.0]
