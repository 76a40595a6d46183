# H-bridge disabled (a driver IC in thermal shutdown): from 0.3 s for 150 ms the bridge applies
# 0 V whatever the ECU asks. The commands keep coming, so this is not a command timeout.
# Expected: u_applied = 0 and AppliedVoltage = 0 on the bus while u_request is the ECU's
# (growing) request; CommandTimeout never set; the spring takes the plate towards limp-home;
# when the bridge comes back the plate returns to 0.4 rad.
base: ../realistic/case1.yaml
name: fault-hbridge-disabled
description: "H-bridge off 0.3-0.45 s: 0 V applied while the ECU keeps commanding"
faults:
  - {kind: hbridge_disabled, start_s: 0.3, duration_s: 0.15}
