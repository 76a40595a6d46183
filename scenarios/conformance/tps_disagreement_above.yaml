# The TPS disagreement just above the contract's threshold: TPS2 off by 0.06 rad, i.e.
# |TPS1 + TPS2 - 5 V| = 0.153 V against the 0.127 V limit. The firmware must go safe from the
# first implausible status and drive again on the 10th plausible one.
base: ../realistic/case1.yaml
name: conformance-tps-disagreement-above
description: "TPS2 off by 0.06 rad (0.153 V, over the 0.127 V threshold) 0.3-0.4 s"
duration_s: 0.8
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 0.3, duration_s: 0.1, angle_error_rad: 0.06}
expect:
  - name: goes_safe
    after: {fault_start: tps_disagreement}
    until: {fault_end: tps_disagreement}
    within_s: 0.002
    signal: ETC_Command.Enable
    equals: 0
  - name: recovers
    after: {fault_end: tps_disagreement}
    within_s: 0.012
    signal: ETC_Command.Enable
    equals: 1
