# Supply sag during a step (cranking): the step from 0.1 to 0.4 rad starts at t = 0 while the
# supply has dropped from 12 V to 4 V for the first 60 ms. The H-bridge can apply at most 4 V:
# the firmware asks for more, the applied voltage is clipped and SupplySaturated is set in
# ETC_Status. The rise is slower than the healthy run's; the step still settles inside its
# bounds once the supply is back, with no end-stop impact, and without a safe state.
base: ../realistic/case1.yaml
name: fault-supply-sag
description: "supply 4 V for the first 60 ms of the 0.1 -> 0.4 rad step"
faults:
  - {kind: supply_sag, start_s: 0.0, duration_s: 0.06, supply_voltage_v: 4.0}
expect:
  - name: clipped_to_the_sag
    after: {fault_start: supply_sag}
    until: {fault_end: supply_sag}
    signal: ETC_Status.AppliedVoltage
    at_most: 4.0
    at_least: -4.0
  - name: keeps_driving
    signal: ETC_Command.Enable
    equals: 1
  - name: settles
    measure: settling_time_s
    band_rad: 0.008
    at_most: 0.25
  - name: no_end_stop
    signal: ETC_Status.EndStopContact
    equals: 0
