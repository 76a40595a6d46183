# 10 mV rms on both TPS tracks at 25 Hz (see paper_case1.yaml): no safe state, normal tracking.
base: ../../../../scenarios/conformance/healthy_noise.yaml
name: vm-conformance-healthy-noise
description: "10 mV rms on both TPS tracks, at 25 Hz after a 0.4 s hold"
duration_s: 1.6
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
expect:
  - {name: keeps_driving, signal: ETC_Command.Enable, equals: 1}
  - {name: settles, after: {step: 1}, measure: settling_time_s, band_rad: 0.008, at_most: 0.6}
