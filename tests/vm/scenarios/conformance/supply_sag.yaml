# The supply at 4 V for the first 5 periods of the step after the hold, at 25 Hz (see
# paper_case1.yaml): clipped to the sag, no safe state, settled within 20 periods, no end stop.
base: ../../../../scenarios/faults/supply_sag.yaml
name: vm-fault-supply-sag
description: "supply 4 V for the first 0.2 s of the 0.1 -> 0.4 rad step, at 25 Hz"
duration_s: 1.8
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: supply_sag, start_s: 0.4, duration_s: 0.2, supply_voltage_v: 4.0}
expect:
  - {name: clipped_to_the_sag, after: {fault_start: supply_sag}, until: {fault_end: supply_sag},
     signal: ETC_Status.AppliedVoltage, at_most: 4.0, at_least: -4.0}
  - {name: keeps_driving, signal: ETC_Command.Enable, equals: 1}
  - {name: settles, after: {step: 1}, measure: settling_time_s, band_rad: 0.008, at_most: 0.8}
  - {name: no_end_stop, signal: ETC_Status.EndStopContact, equals: 0}
