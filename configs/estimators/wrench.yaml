# Wrench QP and localization (crguard.estimators.wrench:WrenchSolver), docs/model.md §10.
# Validated by crguard.estimators.config.WrenchConfig.
contact: point              # point (f_x, f_y) | wrench (needs regularization ≳ 1e-4) | normal
normal: [1.0, 0.0, 0.0]     # known contact normal (local disk frame) for contact: normal
friction_coefficient: 0.5   # friction cone |f_t| ≤ μ f_n for contact: normal
force_bound_n: 200.0        # |f_i| ≤ bound, N
moment_bound_nm: 50.0       # |m_i| ≤ bound, N·m (full wrench)
regularization: 1.0e-9      # ε of ½ε‖λ‖²
weights: null               # residual weights per coordinate (null: identity)
weighting: identity         # identity | threshold | model_error: the fit weighted by the model
                            # error's covariance (docs/model.md §10; needs
                            # thresholds.model_uncertainty)
level_fit: identity         # the fit whose |f| is the policy's level under a weighting:
                            # identity (the unweighted fit) | weighted
candidate_disks: null       # 1-based disks to localize over (null: all)
hysteresis: 0.1             # switch disk only if its fit is 10 % better
eps_abs: 1.0e-12            # proxsuite absolute tolerance
max_iter: 200
