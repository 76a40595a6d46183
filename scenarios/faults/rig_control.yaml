# No fault declared, but the rig obeys ETC_RigFaultCommand (0x100) from a tester on the bus:
# faults are switched on and off at run time and reported in ETC_FaultStatus (0x101), the
# trace's faults_active column and report.json's faults list (source: bus).
base: ../realistic/case1.yaml
name: fault-rig-control
description: "realistic case 1, fault commands accepted over the bus"
rig_control: {accept_fault_commands: true}
