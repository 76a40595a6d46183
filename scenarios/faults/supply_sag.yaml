# Supply sag during a step (cranking): the step from 0.1 to 0.4 rad starts at t = 0 while the
# supply has dropped from 12 V to 4 V for the first 60 ms. The H-bridge can apply at most 4 V:
# the ECU asks for more, the applied voltage is clipped and SupplySaturated is set in
# ETC_Status. Expected: |applied| <= 4 V and SupplySaturated while the ECU asks for more than
# 4 V during the sag; a slower rise than the healthy run; the step still settles inside its
# bounds once the supply is back, with no end-stop impact.
base: ../realistic/case1.yaml
name: fault-supply-sag
description: "supply 4 V for the first 60 ms of the 0.1 -> 0.4 rad step"
faults:
  - {kind: supply_sag, start_s: 0.0, duration_s: 0.06, supply_voltage_v: 4.0}
