# A frozen alive counter on ETC_Status (the classic "stuck sender" of an E2E-protected
# bus): from 0.3 s for 100 ms every status repeats the counter of the first one. Each
# frame is intact (its CRC is recomputed), so only the counter gives it away: a firmware
# must take every repeat as stale and answer none (the conformance check
# commands_without_status), so the ETB times out after 20 ms (CommandTimeout, 0 V) and the
# plate falls towards limp-home; when the counter moves again the firmware answers the first
# status safe (10 were missing), drives again on the 10th, and the plate returns to 0.4 rad.
base: ../realistic/case1.yaml
name: fault-status-counter-freeze
description: "ETC_Status alive counter frozen 0.3-0.4 s: stale statuses rejected, timeout, recovery"
faults:
  - {kind: counter_freeze, target: ETC_Status, start_s: 0.3, duration_s: 0.1}
expect:
  - name: etb_times_out
    after: {fault_start: counter_freeze}
    until: {fault_end: counter_freeze}
    within_s: 0.022
    signal: ETC_Status.CommandTimeout
    equals: 1
  - name: answers_safe_first
    description: the first status after the gap is answered safe (the gap is known only then)
    after: {fault_end: counter_freeze}
    until: {fault_end: counter_freeze, plus_s: 0.0085}
    signal: ETC_Command.Enable
    equals: 0
  - name: recovers
    description: drives again on the 10th plausible status after the gap
    after: {fault_end: counter_freeze}
    within_s: 0.012
    signal: ETC_Command.Enable
    equals: 1
  - name: back_on_target
    after: {fault_end: counter_freeze, plus_s: 0.35}
    measure: max_abs_error_rad
    at_most: 0.008
