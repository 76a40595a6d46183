# The plate stuck for 5 periods at 25 Hz (see paper_case1.yaml) from the moment it passes
# 0.3 rad on its way up after the hold: the ECU keeps driving, no command timeout, settled 15
# periods after the release.
base: ../../../../scenarios/faults/plate_stuck.yaml
name: vm-fault-plate-stuck
description: "plate stuck for 0.2 s from the moment it passes 0.3 rad, at 25 Hz"
duration_s: 2.0
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: plate_stuck, trigger: {angle_above_rad: 0.3}, duration_s: 0.2}
expect:
  - {name: keeps_driving, signal: ETC_Command.Enable, equals: 1}
  - {name: no_command_timeout, signal: ETC_Status.CommandTimeout, equals: 0}
  - {name: settles_after_release, after: {fault_end: plate_stuck}, measure: settling_time_s, band_rad: 0.008,
     at_most: 0.6}
