# TPS2 off by +0.1 rad at 25 Hz (see paper_case1.yaml), for 10 periods once the plate has
# settled: safe within 2 periods, still safe for the 9 plausible statuses after, driving on
# the 10th (allowed: 11 periods), back within 8 mrad 30 periods after the fault.
base: ../../../../scenarios/faults/tps_disagreement.yaml
name: vm-fault-tps-disagreement
description: "TPS2 off by +0.1 rad 1.0-1.4 s, at 25 Hz"
duration_s: 2.9
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 1.0, duration_s: 0.4, angle_error_rad: 0.1}
expect:
  - {name: goes_safe, after: {fault_start: tps_disagreement}, until: {fault_end: tps_disagreement}, within_s: 0.08,
     signal: ETC_Command.Enable, equals: 0}
  - {name: requests_no_voltage, after: {fault_start: tps_disagreement}, until: {fault_end: tps_disagreement},
     within_s: 0.08, signal: ETC_Command.VoltageRequest, equals: 0}
  - {name: stays_safe_while_debouncing, after: {fault_end: tps_disagreement},
     until: {fault_end: tps_disagreement, plus_s: 0.34}, signal: ETC_Command.Enable, equals: 0}
  - {name: recovers, after: {fault_end: tps_disagreement}, within_s: 0.44, signal: ETC_Command.Enable, equals: 1}
  - {name: back_on_target, after: {fault_end: tps_disagreement, plus_s: 1.2}, measure: max_abs_error_rad,
     at_most: 0.008}
