# H-bridge disabled (a driver IC in thermal shutdown): from 0.3 s for 150 ms the bridge applies
# 0 V whatever the ECU asks. The commands keep coming, so this is not a command timeout, and
# the sensors and the status agree: a firmware without an applied-voltage monitor cannot
# tell, and must not go safe. The spring takes the plate towards limp-home; when the bridge
# comes back the plate returns to 0.4 rad.
base: ../realistic/case1.yaml
name: fault-hbridge-disabled
description: "H-bridge off 0.3-0.45 s: 0 V applied while the ECU keeps commanding"
faults:
  - {kind: hbridge_disabled, start_s: 0.3, duration_s: 0.15}
expect:
  - name: zero_volts_applied
    after: {fault_start: hbridge_disabled}
    until: {fault_end: hbridge_disabled}
    signal: ETC_Status.AppliedVoltage
    equals: 0
  - name: keeps_driving
    description: no fault the firmware can see, so no safe state
    signal: ETC_Command.Enable
    equals: 1
  - name: no_command_timeout
    signal: ETC_Status.CommandTimeout
    equals: 0
  - name: back_on_target
    after: {fault_end: hbridge_disabled, plus_s: 0.35}
    measure: max_abs_error_rad
    at_most: 0.008
