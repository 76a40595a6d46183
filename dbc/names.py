"""The names of the contract's messages and signals that the code uses, and nothing else.

:mod:`dbc.contract` checks them against the DBC when it loads and is where the layers above
take them from; they are here, in a module with no import, so that one that needs only a name
(the fault kinds of a scenario: :mod:`emulator.faults`) does not load cantools and python-can
for it (``etcs-hil simulate`` has no bus).
"""

from __future__ import annotations

#: The E2E protection's signals, in every message of the contract (:mod:`dbc.codec`).
CRC_SIGNAL = "CRC"
COUNTER_SIGNAL = "Counter"

COMMAND = "ETC_Command"
STATUS = "ETC_Status"
SENSORS = "ETC_Sensors"
TARGET = "ETC_Target"
LIMITS = "ETC_Limits"
CONTROLLER_DIAG = "ETC_ControllerDiag"
#: Rig control (IDs 0x100-0x10F): fault injection switched at run time, and what is injected now.
RIG_FAULT_COMMAND = "ETC_RigFaultCommand"
FAULT_STATUS = "ETC_FaultStatus"

# The signals the code builds and parses (dbc.messages gives them domain meaning), named here so
# that the contract checks them against the DBC without importing the layer above it.
#: ETC_Status
STATUS_ANGLE = "ThrottleAngle"
STATUS_RATE = "AngularRate"
STATUS_APPLIED_VOLTAGE = "AppliedVoltage"
STATUS_TIMEOUT = "CommandTimeout"
STATUS_SATURATED = "SupplySaturated"
STATUS_END_STOP = "EndStopContact"
STATUS_REJECTED = "CommandRejected"
#: ETC_Command
COMMAND_ENABLE = "Enable"
COMMAND_VOLTAGE = "VoltageRequest"
#: ETC_Sensors
SENSORS_TPS1 = "Tps1Voltage"
SENSORS_TPS2 = "Tps2Voltage"
SENSORS_CURRENT = "MotorCurrent"
#: ETC_Target
TARGET_ANGLE = "TargetAngle"
TARGET_RATE = "TargetRate"
TARGET_ACCEL = "TargetAccel"
#: ETC_Limits, in the order of etcs_common.signals.Reference's last four fields
LIMITS_SIGNALS = ("EnvelopeLow", "EnvelopeHigh", "BoundLow", "BoundHigh")
#: ETC_ControllerDiag
DIAG_LAW = "Law"
DIAG_FAIL_SAFE = "FailSafe"
DIAG_ETA_HAT = "EtaHat"
DIAG_TRACKING_ERROR = "TrackingError"
DIAG_VIRTUAL_ERROR = "VirtualError"
#: ETC_FaultStatus
FAULT_STATUS_RIG_CONTROL = "RigControl"
FAULT_STATUS_LAST_COMMAND = "LastRigCommand"
FAULT_STATUS_ACTIVE = "ActiveFaults"
FAULT_STATUS_COUNT = "ActiveCount"
#: ETC_RigFaultCommand
RIG_ACTIVATE = "Activate"
RIG_VALUE_GIVEN = "ValueGiven"
RIG_KIND = "FaultKind"
RIG_TARGET = "FaultTarget"
RIG_VALUE = "Value"
RIG_DURATION = "Duration"
