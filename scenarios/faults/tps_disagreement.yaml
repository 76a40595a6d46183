# TPS1/TPS2 disagreement: from 0.3 s for 200 ms TPS2 reads as if the plate were 0.1 rad
# further open than it is (TPS1 stays right). Plausibility checks on a real ECU compare
# TPS1 with 5 V - TPS2; here they differ by 0.1 rad x 2.55 V/rad = 0.25 V, twice the
# contract's 0.127 V threshold. On the bus: ETC_Sensors.Tps2Voltage 0.255 V below its healthy
# value, ETC_FaultStatus bit 7 (tps_disagreement) set for exactly 200 periods. The firmware
# must go safe (Enable = 0, 0 V) from the first implausible status, stay safe while the
# tracks disagree, and drive again on the 10th plausible status after they agree again.
base: ../realistic/case1.yaml
name: fault-tps-disagreement
description: "TPS2 off by +0.1 rad 0.3-0.5 s: the redundant tracks disagree"
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 0.3, duration_s: 0.2, angle_error_rad: 0.1}
expect:
  - name: goes_safe
    description: Enable = 0 from the first implausible status, while the tracks disagree
    after: {fault_start: tps_disagreement}
    until: {fault_end: tps_disagreement}
    within_s: 0.002
    signal: ETC_Command.Enable
    equals: 0
  - name: requests_no_voltage
    after: {fault_start: tps_disagreement}
    until: {fault_end: tps_disagreement}
    within_s: 0.002
    signal: ETC_Command.VoltageRequest
    equals: 0
  - name: stays_safe_while_debouncing
    description: the 9 plausible statuses after the fault are still answered safe
    after: {fault_end: tps_disagreement}
    until: {fault_end: tps_disagreement, plus_s: 0.0085}
    signal: ETC_Command.Enable
    equals: 0
  - name: recovers
    description: drives again on the 10th plausible status
    after: {fault_end: tps_disagreement}
    within_s: 0.012
    signal: ETC_Command.Enable
    equals: 1
  - name: back_on_target
    after: {fault_end: tps_disagreement, plus_s: 0.4}
    measure: max_abs_error_rad
    at_most: 0.008
