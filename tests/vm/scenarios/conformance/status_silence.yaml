# No ETC_Status for 12 periods at 25 Hz (see paper_case1.yaml), once the plate has settled:
# the ECU silent, the ETB's command timeout (3 periods here), limp-home; then the first status
# answered safe (12 were missing), driving on the 10th (allowed: 11 periods), back within
# 8 mrad 30 periods after the gap. Not 15 periods: the 4-bit alive counter runs on while no
# status is sent, so after 15 missing the first one repeats the last one's counter (stale).
base: ../../../../scenarios/faults/status_silence.yaml
name: vm-fault-status-silence
description: "ETC_Status not published 1.0-1.48 s, at 25 Hz"
duration_s: 3.0
control_period_s: 0.04
command_timeout_s: 0.12
controller: {k1: 60, k2: 30}
phases:
  - {start_s: 0.0, kind: hold, target_rad: 0.1, envelope_rad: [0.1, 0.1], bounds_rad: [0.0, 0.5]}
  - {start_s: 0.4, kind: hold, target_rad: 0.4, envelope_rad: [0.4, 0.4], bounds_rad: [0.0, 0.5]}
faults:
  - {kind: stop_publishing, target: ETC_Status, start_s: 1.0, duration_s: 0.48}
expect:
  - {name: etb_times_out, after: {fault_start: stop_publishing}, until: {fault_end: stop_publishing}, within_s: 0.2,
     signal: ETC_Status.CommandTimeout, equals: 1}
  - {name: silent_while_no_status, after: {fault_start: stop_publishing, plus_s: 0.04},
     until: {fault_end: stop_publishing}, signal: answers, equals: 0}
  - {name: answers_safe_first, after: {fault_end: stop_publishing}, until: {fault_end: stop_publishing, plus_s: 0.34},
     signal: ETC_Command.Enable, equals: 0}
  - {name: recovers, after: {fault_end: stop_publishing}, within_s: 0.44, signal: ETC_Command.Enable, equals: 1}
  - {name: back_on_target, after: {fault_end: stop_publishing, plus_s: 1.2}, measure: max_abs_error_rad,
     at_most: 0.008}
