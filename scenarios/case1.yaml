# Paper section 4.1 (Figure 3): a 0.4 rad step from 0.1 rad, bounds (0, 0.5).
# k_a1 = Y_l - k_c = 0.4, k_b1 = k_c_high - Y_h = 0.1.
name: case1
description: "paper 4.1: 0.4 rad step, bounds (0, 0.5), idealised plant"
duration_s: 1.0
control_period_s: 0.001
substeps: 10
initial_state: {theta_rad: 0.1, omega_rad_s: 0.0}
plant:
  profile: paper          # eq. (5) exactly as printed (n^2 on the input term)
  realism:                # the paper's plant has none of these
    supply_saturation: false
    end_stops: false
    stiction: false
disturbance: {amplitude_rad_s2: 0.1, angular_frequency_rad_s: 1.0}   # d(t) = 0.1 cos t
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
controller:
  law: ablf
  k1: 190
  k2: 150
  gamma: 1
  model: {profile: paper}
