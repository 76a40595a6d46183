# A stuck plate (ice, a foreign body): on its way up the plate sticks as soon as it passes
# 0.3 rad (a trigger, not a time) and stays there for 80 ms whatever the motor does. The
# firmware pushes harder (the reference ECU's request passes 6 V by the time it comes free;
# the stalled motor draws E / 2.8 ohm on ETC_Sensors.MotorCurrent); sensors and status agree,
# so it must not go safe. When the plate comes free it reaches the target inside the bounds.
base: ../realistic/case1.yaml
name: fault-plate-stuck
description: "plate stuck for 80 ms from the moment it passes 0.3 rad"
faults:
  - {kind: plate_stuck, trigger: {angle_above_rad: 0.3}, duration_s: 0.08}
expect:
  - name: keeps_driving
    signal: ETC_Command.Enable
    equals: 1
  - name: no_command_timeout
    signal: ETC_Status.CommandTimeout
    equals: 0
  - name: settles_after_release
    after: {fault_end: plate_stuck}
    measure: settling_time_s
    band_rad: 0.008
    at_most: 0.15
