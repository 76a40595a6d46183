# The built-in bus contract, etcs.dbc, described as a mapping like any other
# (see dbc/mapping.py and the README's "Testing your own firmware's layout").
# The rig's own messages (ETC_ControllerDiag, ETC_RigFaultCommand, ETC_FaultStatus) are
# not quantities of a throttle body and stay outside the mapping. The throttle body sends
# its messages in this order, the one carrying the angle last (dbc/layout.py).
dbc: etcs.dbc
messages:
  ETC_Limits:
    protection: {kind: crc8_j1850, crc: CRC, counter: Counter}
    signals:
      EnvelopeLow: envelope_low_rad
      EnvelopeHigh: envelope_high_rad
      BoundLow: bound_low_rad
      BoundHigh: bound_high_rad
  ETC_Target:
    protection: {kind: crc8_j1850, crc: CRC, counter: Counter}
    signals:
      TargetAngle: target_angle_rad
      TargetRate: target_rate_rad_s
      TargetAccel: target_accel_rad_s2
  ETC_Sensors:
    protection: {kind: crc8_j1850, crc: CRC, counter: Counter}
    signals:
      Tps1Voltage: tps1_v
      Tps2Voltage: tps2_v
      MotorCurrent: motor_current_a
  ETC_Status:
    protection: {kind: crc8_j1850, crc: CRC, counter: Counter}
    signals:
      ThrottleAngle: angle_rad
      AngularRate: rate_rad_s
      AppliedVoltage: applied_voltage_v
      CommandTimeout: command_timeout
      SupplySaturated: supply_saturated
      EndStopContact: end_stop_contact
      CommandRejected: command_rejected
  ETC_Command:
    protection: {kind: crc8_j1850, crc: CRC, counter: Counter}
    signals:
      VoltageRequest: voltage_request_v
      Enable: enable
