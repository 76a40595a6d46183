# Paper case 2 on a physically consistent throttle body: the input torque is n k_t / R_a
# (not n^2), the H-bridge is limited to the 12 V supply, the plate stops at 0 and pi/2,
# static friction holds it at rest (Karnopp), and the limp-home preload has a 1 mrad
# compliant zone. The ECU's nominal model is the realistic one too, and its output is
# limited to its 12 V supply.
base: ../case2.yaml
name: case2-realistic
description: "paper case 2 on the realistic plant (12 V supply, end stops, stiction)"
plant:
  profile: realistic
  params: {preload_band_rad: 0.001}
  realism: {supply_saturation: true, end_stops: true, stiction: true}
controller:
  output_limit_v: 12.0
  model: {profile: realistic, params: {preload_band_rad: 0.001}}
