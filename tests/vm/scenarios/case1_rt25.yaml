# Case 1 (paper 4.1) for real time inside the software-emulated VM.
#
# Rate: 25 Hz. The VM holds 50 Hz on an idle host (67 Hz overruns a third of its
# periods), but a busy host stalls its vCPUs for 10-70 ms now and then and the Python
# controller answers in 5-15 ms; half the highest rate leaves room for both.
# Gains: at 40 ms with up to 1.5 periods of delay, k1 = 60, k2 = 30 hold (the paper's
# k1 = 190, k2 = 150 are for 1 kHz and diverge here).
# Start: a 0.4 s hold at the initial angle before the step, so the first periods of
# freshly started processes (which run late) pass while nothing moves.
# Timeout: three periods (the 20 ms default is half a period: every command later
# than the one before it would cut the motor).
base: ../../../scenarios/case1.yaml
name: case1_rt25
description: "paper 4.1 at 25 Hz after a 0.4 s hold, for real time inside the VM"
control_period_s: 0.04
substeps: 10
command_timeout_s: 0.12
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
controller:
  k1: 60
  k2: 30
