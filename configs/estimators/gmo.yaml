# Generalized momentum observer (crguard.estimators.gmo:MomentumObserver), docs/model.md §8.
# Units in the key names: _s seconds, _per_s 1/s. Validated by crguard.estimators.config.GmoConfig.
dt_s: 0.001                 # sample period (the service replaces it by 1 / loop.rate_hz)
timing_tolerance: 0.25      # a sample > 25 % off dt_s is a timing fault: flagged, observer restarts
include_friction: true      # tendon friction Q_f in β (docs/model.md §6)
include_damping: true       # D q̇ in β (zero on the reference robot)
compile: false              # torch.compile the model at build (slow build, fast cycles)
gain_per_s: 20.0            # K_o, diagonal (one value or one per coordinate); K_o·dt_s < 1 enforced
window:
  kind: none                # none | reset | sliding  (reset dips to 0 every n_w; sliding: DC gain
  n_w: 500                  #   K_o·T_w/(1 + K_o·T_w), T_w = n_w·dt_s); n_w·dt_s·K_o ≥ 1 enforced
velocity:
  source: kalman            # kalman (model-based, recommended) | backward (plain, for comparison)
                            # | given (the caller passes q̇)
  kalman: null              # StateEstimatorConfig for the internal filter (see state_estimator.yaml)
