# The nominal simulated closed loop that replans from the measured state: when a ball is
# more than 4 mm off its plan, or the rest of the plan moved to where the balls are would
# bring two of them too close, a new plan from the estimate to the goals is made and,
# once it passes the independent check, followed from 0.1 s after the trigger.
base: simulation.yaml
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
