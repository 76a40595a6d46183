# A firmware-shaped layout (mappings/firmware_a.dbc): Motorola byte order, a multiplexed
# sensor message, angles in per cent of opening, rates in deg/s, a duty-cycle command with a
# direction bit, AUTOSAR E2E Profiles 1 and 2 and a sum checksum.
dbc: firmware_a.dbc
messages:
  ETB_Position:
    protection: {kind: autosar_p1, data_id: 0x1A0, data_id_mode: both, crc: PosCrc, counter: PosAlive}
    signals:
      ThrottlePct: {quantity: angle_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5707963267948966}}
      ThrottleRate: {quantity: rate_rad_s, conversion: {kind: linear, scale: 57.29577951308232}}
      TimeoutFlag: command_timeout
      SaturatedFlag: supply_saturated
      EndStopFlag: end_stop_contact
      RejectedFlag: command_rejected
  ETB_Sensors:
    protection: {kind: sum8, crc: SensSum, counter: SensAlive}
    signals:
      Tps1: {quantity: tps1_v, multiplexer: 0}
      AppliedVolt: {quantity: applied_voltage_v, multiplexer: 0}
      Tps2: {quantity: tps2_v, multiplexer: 1}
      MotorCurrent: {quantity: motor_current_a, multiplexer: 1}
  ECU_ThrottleCmd:
    protection: {kind: autosar_p2, data_id_list: [0x10, 0x21, 0x32, 0x43, 0x54, 0x65, 0x76, 0x87,
                                                  0x98, 0xA9, 0xBA, 0xCB, 0xDC, 0xED, 0xFE, 0x0F]}
    signals:
      DutyCycle: {quantity: voltage_request_v,
                  conversion: {kind: duty_cycle, supply_v: 12.0, direction_signal: Direction, opening: 1, closing: 0}}
      Enable: enable
      ReservedBits: {constant: 0}
  RIG_Target:
    signals:
      TargetPct: {quantity: target_angle_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5707963267948966}}
      TargetRate: {quantity: target_rate_rad_s, conversion: {kind: linear, scale: 57.29577951308232}}
      TargetAccel: target_accel_rad_s2
  RIG_Limits:
    signals:
      EnvelopeLowPct: {quantity: envelope_low_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5707963267948966}}
      EnvelopeHighPct: {quantity: envelope_high_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5707963267948966}}
      BoundLowPct: {quantity: bound_low_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5707963267948966}}
      BoundHighPct: {quantity: bound_high_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5707963267948966}}
