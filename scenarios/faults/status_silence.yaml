# Command timeout and limp-home: the throttle stops publishing ETC_Status for 150 ms once the
# plate has settled at 0.4 rad. A firmware answers statuses, so it must go quiet (the
# conformance check commands_without_status); after command_timeout_s (20 ms) without a
# valid command the ETB applies 0 V and raises CommandTimeout, and the return spring takes
# the plate towards limp-home. When the statuses return, the firmware answers the first one
# safe (10 were missing), drives again on the 10th plausible one, and the plate climbs back.
base: ../realistic/case1.yaml
name: fault-status-silence
description: "ETC_Status not published 0.3-0.45 s: ECU silent, command timeout, limp-home, recovery"
faults:
  - {kind: stop_publishing, target: ETC_Status, start_s: 0.3, duration_s: 0.15}
expect:
  - name: etb_times_out
    description: the ETB's command timeout, 20 ms after the last answer, until the statuses return
    after: {fault_start: stop_publishing}
    until: {fault_end: stop_publishing}
    within_s: 0.022
    signal: ETC_Status.CommandTimeout
    equals: 1
  - name: silent_while_no_status
    after: {fault_start: stop_publishing, plus_s: 0.001}
    until: {fault_end: stop_publishing}
    signal: answers
    equals: 0
  - name: answers_safe_first
    description: the first status after the gap is answered safe (the gap is known only then)
    after: {fault_end: stop_publishing}
    until: {fault_end: stop_publishing, plus_s: 0.0085}
    signal: ETC_Command.Enable
    equals: 0
  - name: recovers
    description: drives again on the 10th plausible status after the gap
    after: {fault_end: stop_publishing}
    within_s: 0.012
    signal: ETC_Command.Enable
    equals: 1
  - name: back_on_target
    after: {fault_end: stop_publishing, plus_s: 0.35}
    measure: max_abs_error_rad
    at_most: 0.008
