# A step that needs the full 12 V supply (the paper's case 2 on the realistic plant): the
# firmware saturates and must not wind up: it settles, holds the 2 % band and keeps the bounds.
base: ../realistic/case2.yaml
name: conformance-full-supply-step
description: "realistic case 2: the supply saturates; settle without wind-up"
expect:
  - name: keeps_driving
    signal: ETC_Command.Enable
    equals: 1
  - name: settles_the_first_step
    until: {step: 1}
    measure: settling_time_s
    band_rad: 0.016
    at_most: 0.2
  - name: settles_after_the_transition
    after: {step: 2}
    measure: settling_time_s
    band_rad: 0.008
    at_most: 0.3
  - name: holds_the_band
    after: {t_s: 1.2}
    measure: max_abs_error_rad
    at_most: 0.008
