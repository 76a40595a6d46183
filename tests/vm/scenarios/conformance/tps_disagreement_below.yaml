# TPS2 off by 0.04 rad (0.102 V, under the 0.127 V threshold) at 25 Hz (see paper_case1.yaml),
# for 20 periods: no safe state.
base: ../../../../scenarios/conformance/tps_disagreement_below.yaml
name: vm-conformance-tps-disagreement-below
description: "TPS2 off by 0.04 rad 1.0-1.8 s, at 25 Hz: no safe state"
duration_s: 2.0
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 1.0, duration_s: 0.8, angle_error_rad: 0.04}
