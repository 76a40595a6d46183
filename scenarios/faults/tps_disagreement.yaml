# TPS1/TPS2 disagreement: from 0.3 s for 200 ms TPS2 reads as if the plate were 0.1 rad
# further open than it is (TPS1 stays right). Plausibility checks on a real ECU compare
# TPS1 with 5 V - TPS2; here they differ by 0.1 rad x 2.55 V/rad = 0.25 V.
# Expected on the bus: ETC_Sensors.Tps2Voltage 0.255 V below its healthy value, TPS1 as
# before, ETC_FaultStatus bit 6 (tps_disagreement) set, faults_active = 64 in the trace
# for exactly 200 periods. An ECU that checks plausibility must go to its fail-safe (motor
# off) within a few periods; one that only reads ETC_Status does not notice.
base: ../realistic/case1.yaml
name: fault-tps-disagreement
description: "TPS2 off by +0.1 rad 0.3-0.5 s: the redundant tracks disagree"
faults:
  - {kind: tps_disagreement, target: tps2, start_s: 0.3, duration_s: 0.2, angle_error_rad: 0.1}
