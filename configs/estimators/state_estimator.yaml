# Extended Kalman filter on [q; p = M q̇; d] (crguard.estimators.state_estimation), docs/model.md §§3, 8.
# Noise is specified at the sensors. Validated by crguard.estimators.config.StateEstimatorConfig.
dt_s: 0.001
timing_tolerance: 0.25
include_friction: true
include_damping: true
compile: false
noise:
  string_std_m: 1.0e-4          # string encoders (AM4096-based: 0.1 mm mean error, paper)
  motor_counts: 1.0             # motor-encoder quantization, counts
  counts_per_motor_rev: 4096.0  # (docs/robot.md)
  motor_to_capstan_ratio: 124.0 # 62:1 gearhead × 2 pinion–gear (docs/robot.md)
  modal_std_per_m: 0.0          # extra noise on q itself (synthetic studies only), 1/m std
force_walk: 1.0                 # random walk of the unknown generalized force d, N·m²/√s
force_noise: 1.0e-3             # white generalized-force noise on ṗ, N·m²·√s
settle_cycles: 40               # cycles after a (re)start before q̇ is reported ready
initial_std: [1.0e-2, 1.0e-2, 1.0]   # q (1/m), p (N·m²·s), d (N·m²)
