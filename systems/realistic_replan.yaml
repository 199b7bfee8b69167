# The realistic simulated closed loop (systems/realistic.yaml) that replans from the
# measured state, with the settings of systems/simulation_replan.yaml.
base: realistic.yaml
replan:
  enabled: true
  error_threshold_m: 0.004
  check_separation: true
  lead_s: 0.1
  min_interval_s: 0.3
  min_horizon_s: 0.6
  held_speed_mps: 0.05
  held_error_m: 0.002
  held_retry_s: 0.3
  pushed_alone: true
  time_limit_s: 10.0
