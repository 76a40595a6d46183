# Paper section 4.2 (Figure 4): a gear shift. 0.8 rad in bounds (0, 0.9) until 0.6 s,
# a linear transition over 0.6-0.7 s (the paper's replacement of the jump, so that
# Assumption 1 holds), then 0.4 rad in bounds (0, 0.5) until 5 s.
# During the transition the target, Y_l = Y_h and the upper bound move together, so
# k_b1 stays 0.1 and k_a1 goes from 0.8 to 0.4.
name: case2
description: "paper 4.2: shift 0.8 -> 0.4 rad over 0.6-0.7 s, bounds (0, 0.9) -> (0, 0.5), idealised plant"
duration_s: 5.0
control_period_s: 0.001
substeps: 10
initial_state: {theta_rad: 0.1, omega_rad_s: 0.0}
plant:
  profile: paper
  realism:
    supply_saturation: false
    end_stops: false
    stiction: false
disturbance: {amplitude_rad_s2: 0.1, angular_frequency_rad_s: 1.0}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.8, envelope_rad: [0.8, 0.8], bounds_rad: [0.0, 0.9]}
  - {start_s: 0.6, kind: transition}
  - {start_s: 0.7, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
controller:
  law: ablf
  k1: 190
  k2: 150
  gamma: 1
  model: {profile: paper}
