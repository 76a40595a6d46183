# The paper's case1 on the realistic plant, as any firmware on the contract must track it: settle
# within the stated time (the contract's, not the reference law's: a PD firmware with
# feed-forward and a small integral meets it) and hold the 2 % band.
base: ../realistic/case1.yaml
name: conformance-nominal-case1
description: "realistic case1: settle and hold the band"
expect:
  - name: keeps_driving
    signal: ETC_Command.Enable
    equals: 1
  - name: settles
    measure: settling_time_s
    band_rad: 0.008
    at_most: 0.3
  - name: answers_in_time
    measure: max_latency_s
    at_most: 0.5
