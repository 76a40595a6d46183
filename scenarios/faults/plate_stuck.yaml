# A stuck plate (ice, a foreign body): on its way up the plate sticks as soon as it passes
# 0.3 rad (a trigger, not a time) and stays there for 80 ms whatever the motor does.
# Expected: the plate angle constant while the fault holds; the ECU pushes harder (its
# request rises to the 12 V supply, SupplySaturated, the stalled motor draws its stall
# current, 12 V / 2.8 ohm = 4.3 A, on ETC_Sensors.MotorCurrent); when the plate comes free
# it reaches the target and stays inside the bounds (0, 0.5) rad.
base: ../realistic/case1.yaml
name: fault-plate-stuck
description: "plate stuck for 80 ms from the moment it passes 0.3 rad"
faults:
  - {kind: plate_stuck, trigger: {angle_above_rad: 0.3}, duration_s: 0.08}
