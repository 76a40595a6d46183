# A frozen alive counter on ETC_Status (the classic "stuck sender" of an E2E-protected
# bus): from 0.3 s for 100 ms every status repeats the counter of the first one. Each
# frame is intact (its CRC is recomputed), so only the counter gives it away. Expected: the
# ECU's receiver rejects every repeat as stale (ETC_Status:stale_counter, one fewer than the
# frozen frames) and answers none, so the emulator times out after 20 ms (CommandTimeout,
# 0 V) and the plate falls towards limp-home; when the counter moves again the ECU answers
# at once (the receiver counts the counter jump as lost frames) and the plate returns to 0.4 rad.
base: ../realistic/case1.yaml
name: fault-status-counter-freeze
description: "ETC_Status alive counter frozen 0.3-0.4 s: stale statuses rejected, timeout, recovery"
faults:
  - {kind: counter_freeze, target: ETC_Status, start_s: 0.3, duration_s: 0.1}
