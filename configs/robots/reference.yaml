# The reference two-segment continuum robot (docs/robot.md).
#
# Units: SI throughout (m, kg, s, N, N·m, rad); angles in degrees where a key says `_deg`.
# Sources: (paper) = Johnston, Shihora, Simaan, arXiv 2505.03044; (ref) = a physically
# consistent reference value for a robot of this size, to be replaced by calibration
# (docs/model.md §13). Validate with `crguard config check configs/robots/reference.yaml`.
robot:
  name: reference-two-segment
  gravity_world_m_per_s2: [0.0, 0.0, -9.81]   # world z up (ref)
  dtype: float64
  segments:
    proximal:
      length_m: 0.320                  # (ref) same layout as distal (docs/robot.md)
      n_modes: 3                       # Chebyshev T0, T1, T2 per direction (paper)
      n_nodes: 24                      # integration intervals (docs/model.md §1 choice)
      damping: 0.0                     # N·m·s, none (paper neglects viscous effects)
      mounting:
        position_m: [0.0, 0.0, 0.0]
        rotation_rpy_deg: [0.0, 90.0, 0.0]   # base z along world x: horizontal (issue 2)
      backbone:
        bending_stiffness_nm2: [20.0, 20.0]  # EI_x, EI_y incl. bellows (ref; carries distal)
        mass_per_length_kg_per_m: 0.1824     # Ø 6 mm NiTi, ρ = 6450 kg/m³ (ref)
        diameter_m: 0.006                    # (ref)
      disks:                                 # 5 spacers at i·L/6 + end disk (ref)
        - {s_m: 0.0533333333333333, mass_kg: 0.20, radius_m: 0.05}   # incl. bellows share (ref)
        - {s_m: 0.1066666666666667, mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.16,               mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.2133333333333333, mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.2666666666666667, mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.32,               mass_kg: 0.40, radius_m: 0.05}   # end disk (ref)
      tendons:
        pitch_radius_m: 0.030          # r_t (ref)
        loop_angles_deg: [90.0, 180.0] # side A of capstans 1, 2 (ref)
        legs_per_side: 2               # (ref, docs/model.md §3)
        capstan_radius_m: 0.007        # r_c: 360° capstan ≈ 42° bending (paper, derived)
        pretension_n: 208.0            # f_pl per side (paper)
        friction_mu: [0.10, 0.10]      # per capstan, before calibration (ref)
        friction_v_eps_m_per_s: 1.0e-3 # smooth-sign width (ref)
      actuation:                       # Maxon DCX22L + GPX22HP 62:1 (paper)
        motor_rotor_inertia_kgm2: 8.8e-7
        gearhead_inertia_kgm2: 5.0e-8
        gearhead_ratio: 62.0           # (paper)
        pinion_inertia_kgm2: 2.0e-7
        gear_inertia_kgm2: 4.0e-6
        pinion_gear_ratio: 2.0
        capstan_inertia_kgm2: 2.0e-5   # capstan + shaft
        torque_constant_nm_per_a: 0.0192   # (ref)
        efficiency: 0.75                   # gearhead + gear pair (ref)
        encoder_counts_per_motor_rev: 4096 # quadrature counts (ref)
        torque_limit_nm: 2.0               # capstan torque limit in the studies (paper)
      string_encoders:                 # AM4096 12-bit based (paper); disks 2, 4 → end disk (ref)
        - {from_disk: 2, angle_deg: 90.0,  radius_m: 0.040}
        - {from_disk: 2, angle_deg: 180.0, radius_m: 0.040}
        - {from_disk: 4, angle_deg: 90.0,  radius_m: 0.040}
        - {from_disk: 4, angle_deg: 180.0, radius_m: 0.040}
    distal:
      length_m: 0.320                  # 4th of 5 spacer disks at 213.293 mm (paper)
      n_modes: 3
      n_nodes: 24
      damping: 0.0
      mounting:
        position_m: [0.0, 0.0, 0.0]
        rotation_rpy_deg: [0.0, 90.0, 0.0]
      backbone:
        bending_stiffness_nm2: [6.0, 6.0]    # EI incl. bellows, before calibration (ref)
        mass_per_length_kg_per_m: 0.1824     # (ref)
        diameter_m: 0.006
      disks:
        - {s_m: 0.0533333333333333, mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.1066666666666667, mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.16,               mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.2133333333333333, mass_kg: 0.20, radius_m: 0.05}   # 4th: paper 213.293 mm
        - {s_m: 0.2666666666666667, mass_kg: 0.20, radius_m: 0.05}
        - {s_m: 0.32,               mass_kg: 0.40, radius_m: 0.05}   # end disk (ref)
      tendons:
        pitch_radius_m: 0.030
        loop_angles_deg: [90.0, 180.0]
        legs_per_side: 2
        capstan_radius_m: 0.007
        pretension_n: 208.0            # (paper)
        friction_mu: [0.10, 0.10]
        friction_v_eps_m_per_s: 1.0e-3
      actuation:
        motor_rotor_inertia_kgm2: 8.8e-7
        gearhead_inertia_kgm2: 5.0e-8
        gearhead_ratio: 62.0
        pinion_inertia_kgm2: 2.0e-7
        gear_inertia_kgm2: 4.0e-6
        pinion_gear_ratio: 2.0
        capstan_inertia_kgm2: 2.0e-5
        torque_constant_nm_per_a: 0.0192
        efficiency: 0.75
        encoder_counts_per_motor_rev: 4096
        torque_limit_nm: 2.0
      string_encoders:
        - {from_disk: 2, angle_deg: 90.0,  radius_m: 0.040}
        - {from_disk: 2, angle_deg: 180.0, radius_m: 0.040}
        - {from_disk: 4, angle_deg: 90.0,  radius_m: 0.040}
        - {from_disk: 4, angle_deg: 180.0, radius_m: 0.040}
  coupling:
    parent: proximal
    child: distal
    elbow:
      axis: [0.0, 0.0, 1.0]            # proximal end-disk z (docs/robot.md choice)
      actuated: false                  # locked unless a run commands it
      rotor_inertia_kgm2: 2.0e-3       # reflected elbow inertia (ref)
      offset_m: 0.0
    lumped_child:                      # distal + actuation unit + elbow motor (docs/robot.md)
      mass_kg: 2.6
      com_offset_m: [0.0, 0.0, 0.16]   # 0.16 m beyond the proximal end disk along its z
      inertia_kgm2: [0.0221867, 0.0221867, 0.0]   # slender 0.32 m body: m·l²/12 (ref)
    child_motor_axes: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]   # (ref)
    motor_reaction_on_parent: false    # distal motors are in the lumped actuation unit (ref)
