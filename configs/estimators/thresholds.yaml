# Dynamic thresholds and detection (crguard.estimators.thresholds), docs/model.md §11.
# Validated by crguard.estimators.config.ThresholdConfig.
state_error_fraction: [0.05, 0.05, 0.05]  # |Δx| = fraction·|x| + floor, for [q, q̇, q̈]
state_error_floor: [1.0e-3, 1.0e-2, 1.0]  # 1/m, 1/(m·s), 1/(m·s²)
residual_noise: 0.05                      # N·m², residual noise floor (one or one per coordinate)
consecutive: 3                            # cycles over threshold before a contact (docs/robot.md)
release: 3                                # cycles under before release (≥ GMO re-convergence
                                          # to threshold when a reset window is used)
