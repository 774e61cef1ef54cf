# Calibration chirp (docs/model.md §13): θ(t) = θ_max sin(2π (f₁ t + (f₀ − f₁) t²/(2 t_f)) + φ₀),
# f₁ = 0.01 Hz → f₀ = 0.25 Hz over t_f = 6 s, θ_max = 360°, φ₀ = 90° (≈ 42° of bending on the
# paper's robot), on both distal capstans (capstan 2 a quarter period behind: φ₀ = 0°), the
# proximal segment holding. No contact. Record q(t) and τ(t) to fit EI and friction.
scenario:
  name: chirp
  description: distal calibration chirp 0.01 -> 0.25 Hz over 6 s, 360 deg, no contact
  duration_s: 6.5
  seed: 2
  physics:
    dt_s: 0.0025                   # 400 Hz, as the default scenario (stable, and light)
    integrator: semi_implicit_euler
    start: equilibrium             # at rest at the chirp's start (capstan 1 at +360°)
  sensors:
    rate_hz: 400.0                 # twice the service's 200 Hz loop
  controller:
    kp_nm_per_rad: 20.0
    kd_nm_s_per_rad: 1.0
  capstans:
    distal:
      - angle_deg: {kind: chirp, amplitude: 360.0, f_start_hz: 0.01, f_end_hz: 0.25,
                    sweep_s: 6.0, phase_deg: 90.0}
      - angle_deg: {kind: chirp, amplitude: 360.0, f_start_hz: 0.01, f_end_hz: 0.25,
                    sweep_s: 6.0, phase_deg: 0.0}
  contacts: []
  skin:
    rate_hz: 200.0                 # every 2nd sensor cycle
