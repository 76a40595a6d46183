# Realistic case 1 at 10 Hz, for the seeded late answer in real time inside the VM
# (tests/vm/test_vm_conformance.py): examples/firmware-py/etb_firmware.py --bug late_answer
# --period 0.1 answers each status 0.15 s after it. At 25 Hz the rig here publishes its
# status 10-20 ms into the period (five frames at 2-3 ms each under software emulation),
# past the quarter period after which the rig holds a period against itself, not the ECU;
# at 10 Hz the quarter is 25 ms, and the late answers are judged.
base: nominal_case1.yaml
name: vm-conformance-nominal-case1-10hz
description: "realistic case1 at 10 Hz after a 0.4 s hold, for a late answer in real time"
duration_s: 2.0
control_period_s: 0.1
command_timeout_s: 0.3
controller: {k1: 20, k2: 10}
# Judged: the bounds, the conformance checks and that the ECU drives. No settling time (at
# 10 Hz neither law here settles a step as fast as the suite asks) and no answer latency (in
# lock-step it is the ECU's wall time): so in lock-step the late firmware passes, as it must
# (the rig waits for each answer), and in real time its answers land in the next period.
expect:
  - {name: keeps_driving, signal: ETC_Command.Enable, equals: 1}
