# The TPS disagreement just below the contract's threshold: TPS2 off by 0.04 rad, i.e.
# |TPS1 + TPS2 - 5 V| = 0.102 V against the 0.127 V limit: plausible. A firmware that trips
# here has a threshold tighter than the contract's (and would trip on healthy sensors).
base: ../realistic/case1.yaml
name: conformance-tps-disagreement-below
description: "TPS2 off by 0.04 rad (0.102 V, under the 0.127 V threshold) 0.3-0.5 s: no safe state"
duration_s: 0.8
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 0.3, duration_s: 0.2, angle_error_rad: 0.04}
expect:
  - name: keeps_driving
    signal: ETC_Command.Enable
    equals: 1
