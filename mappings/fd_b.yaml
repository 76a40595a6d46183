# A CAN FD layout with extended IDs (mappings/fd_b.dbc): 12-, 16- and 32-byte frames with
# bit-rate switch, angles in degrees, an 8-bit counter with CRC-8 SAE J1850, 32-bit signals.
dbc: fd_b.dbc
messages:
  ThrottleStateFD:
    protection: {kind: crc8_j1850, crc: StateCrc, counter: StateCounter}
    signals:
      AngleDeg: {quantity: angle_rad, conversion: {kind: linear, scale: 57.29577951308232}}
      RateDps: {quantity: rate_rad_s, conversion: {kind: linear, scale: 57.29577951308232}}
      AppliedVoltage: applied_voltage_v
      Tps1: tps1_v
      Tps2: tps2_v
      CurrentA: motor_current_a
      Timeout: command_timeout
      Saturated: supply_saturated
      EndStop: end_stop_contact
      Rejected: command_rejected
  MotorCommandFD:
    protection: {kind: crc8_j1850, crc: CmdCrc, counter: CmdCounter}
    signals:
      VoltageCmd: voltage_request_v
      DriveEnable: enable
  RigReferenceFD:
    protection: {kind: counter, counter: RefCounter}
    signals:
      TargetDeg: {quantity: target_angle_rad, conversion: {kind: linear, scale: 57.29577951308232}}
      TargetRateDps: {quantity: target_rate_rad_s, conversion: {kind: linear, scale: 57.29577951308232}}
      TargetAccel: target_accel_rad_s2
      EnvelopeLowDeg: {quantity: envelope_low_rad, conversion: {kind: linear, scale: 57.29577951308232}}
      EnvelopeHighDeg: {quantity: envelope_high_rad, conversion: {kind: linear, scale: 57.29577951308232}}
      BoundLowDeg: {quantity: bound_low_rad, conversion: {kind: linear, scale: 57.29577951308232}}
      BoundHighDeg: {quantity: bound_high_rad, conversion: {kind: linear, scale: 57.29577951308232}}
