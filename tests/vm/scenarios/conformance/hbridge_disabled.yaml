# The H-bridge off for 8 periods at 25 Hz (see paper_case1.yaml), once the plate has settled:
# the ECU keeps driving (it cannot tell), no command timeout, back within 8 mrad 20 periods after.
base: ../../../../scenarios/faults/hbridge_disabled.yaml
name: vm-fault-hbridge-disabled
description: "H-bridge off 1.0-1.32 s, at 25 Hz"
duration_s: 2.4
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: hbridge_disabled, start_s: 1.0, duration_s: 0.32}
expect:
  - {name: zero_volts_applied, after: {fault_start: hbridge_disabled}, until: {fault_end: hbridge_disabled},
     signal: ETC_Status.AppliedVoltage, equals: 0}
  - {name: keeps_driving, signal: ETC_Command.Enable, equals: 1}
  - {name: no_command_timeout, signal: ETC_Status.CommandTimeout, equals: 0}
  - {name: back_on_target, after: {fault_end: hbridge_disabled, plus_s: 0.8}, measure: max_abs_error_rad,
     at_most: 0.008}
