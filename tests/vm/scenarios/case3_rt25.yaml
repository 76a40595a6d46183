# Case 3 (paper 4.3) for real time inside the VM: rate, gains, hold and timeout as in
# case1_rt25.yaml.
#
# The paper starts at 0.12 rad, a tracking error of -0.28 rad against a barrier at
# -0.3 rad: at 1 kHz the ABLF holds it, a 40 ms loop overshoots through the barrier.
# Here the plate holds 0.3 rad, then the same sine (offset, amplitude, frequency,
# envelope, bounds) starts at its offset (phase -0.8 rad at t = 0.4 s): error -0.1 rad.
base: ../../../scenarios/case3.yaml
name: case3_rt25
description: "paper 4.3 at 25 Hz after a 0.4 s hold at 0.3 rad, for real time inside the VM"
control_period_s: 0.04
substeps: 10
command_timeout_s: 0.12
initial_state: {theta_rad: 0.3, omega_rad_s: 0.0}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.3, envelope_rad: [0.3, 0.3], bounds_rad: [0.0, 0.65]}
  - kind: sine
    start_s: 0.4
    sine_offset_rad: 0.4
    sine_amplitude_rad: 0.1
    sine_angular_frequency_rad_s: 2.0
    sine_phase_rad: -0.8
    envelope_rad: [0.3, 0.5]
    bounds_rad: [0.0, 0.65]
controller:
  k1: 60
  k2: 30
