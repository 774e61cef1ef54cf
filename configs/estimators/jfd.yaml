# Joint force/torque deviation (crguard.estimators.jfd:JointForceDeviation), docs/model.md §9.
# Validated by crguard.estimators.config.JfdConfig.
dt_s: 0.001
timing_tolerance: 0.25
include_friction: true
include_damping: true
compile: false
differences: central        # central: time-aligned at k−1, O(dt²) | backward: O(dt)
filter:
  enabled: true
  length_samples: 200       # causal FIR over the last 200 samples (paper)
  width_samples: null       # Gaussian σ in samples; null → length/6
  centre_samples: null      # lag of the peak; null → (length−1)/2 (centred: ~100 samples delay);
                            # 0 → the half-Gaussian at lag 0 (much noisier, docs/model.md §9)
