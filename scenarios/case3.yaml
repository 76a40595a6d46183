# Paper section 4.3 (Figure 5): target 0.4 + 0.1 sin(2t) rad from 0.12 rad, bounds (0, 0.65).
# Y_l = 0.3, Y_h = 0.5, so k_a1 = 0.3 and k_b1 = 0.15.
name: case3
description: "paper 4.3: 0.4 + 0.1 sin(2t) rad, bounds (0, 0.65), idealised plant"
duration_s: 5.0
control_period_s: 0.001
substeps: 10
initial_state: {theta_rad: 0.12, omega_rad_s: 0.0}
plant:
  profile: paper
  realism:
    supply_saturation: false
    end_stops: false
    stiction: false
disturbance: {amplitude_rad_s2: 0.1, angular_frequency_rad_s: 1.0}
phases:
  - kind: sine
    start_s: 0.0
    sine_offset_rad: 0.4
    sine_amplitude_rad: 0.1
    sine_angular_frequency_rad_s: 2.0
    envelope_rad: [0.3, 0.5]
    bounds_rad: [0.0, 0.65]
controller:
  law: ablf
  k1: 190
  k2: 150
  gamma: 1
  model: {profile: paper}
