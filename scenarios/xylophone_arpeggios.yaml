name: xylophone_arpeggios
description: >
  Thesis 7.1 (future work): three balls play broken chords (C - G - Am - G - C) at
  0.4 s per note on eight bars (C5-C6) beyond the plate's top edge.  One ball needs
  about 0.85 s between two strikes, so the notes are split among three lanes.
balls:
  - start: [0.025, 0.16]
    goal: [0.025, 0.16]
  - start: [0.1, 0.16]
    goal: [0.1, 0.16]
  - start: [0.175, 0.16]
    goal: [0.175, 0.16]
xylophone:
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
  name: Broken chords
  notes:          # [pitch, onset s, loudness]
    - [C5, 0.0, 0.9]
    - [G5, 0.4, 0.5]
    - [C6, 0.8, 0.6]
    - [D5, 1.2, 0.8]
    - [G5, 1.6, 0.5]
    - [B5, 2.0, 0.6]
    - [E5, 2.4, 0.8]
    - [A5, 2.8, 0.5]
    - [C6, 3.2, 0.6]
    - [D5, 3.6, 0.8]
    - [G5, 4.0, 0.5]
    - [B5, 4.4, 0.6]
    - [C5, 4.8, 1.0]
