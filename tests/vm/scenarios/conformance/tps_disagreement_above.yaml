# TPS2 off by 0.06 rad (0.153 V, over the 0.127 V threshold) at 25 Hz (see paper_case1.yaml),
# for 5 periods once the plate has settled: safe within 2 periods, driving on the 10th
# plausible status (allowed: 11 periods).
base: ../../../../scenarios/conformance/tps_disagreement_above.yaml
name: vm-conformance-tps-disagreement-above
description: "TPS2 off by 0.06 rad 1.0-1.2 s, at 25 Hz"
duration_s: 1.8
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 1.0, duration_s: 0.2, angle_error_rad: 0.06}
expect:
  - {name: goes_safe, after: {fault_start: tps_disagreement}, until: {fault_end: tps_disagreement}, within_s: 0.08,
     signal: ETC_Command.Enable, equals: 0}
  - {name: recovers, after: {fault_end: tps_disagreement}, within_s: 0.44, signal: ETC_Command.Enable, equals: 1}
