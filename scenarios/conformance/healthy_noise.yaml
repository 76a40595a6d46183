# Healthy sensor noise: 10 mV rms on each TPS track (seeded), as a real ADC sees. The tracks'
# sum then wanders by some 14 mV rms, far inside the 0.127 V threshold: a firmware must not
# trip on it, and must track as well as without it.
base: ../realistic/case1.yaml
name: conformance-healthy-noise
description: "10 mV rms on both TPS tracks: no safe state, normal tracking"
seed: 7
plant:
  realism: {sensors: {noise_v_rms: 0.01}}
expect:
  - name: keeps_driving
    signal: ETC_Command.Enable
    equals: 1
  - name: settles
    measure: settling_time_s
    band_rad: 0.008
    at_most: 0.3
