# Command timeout and limp-home: the throttle stops publishing ETC_Status for 150 ms once the
# plate has settled at 0.4 rad. The reference ECU answers statuses, so it goes quiet; after
# command_timeout_s (20 ms) without a valid command the emulator applies 0 V and raises
# CommandTimeout, and the return spring takes the plate down to limp-home (0.0349 rad).
# Expected: CommandTimeout in the trace from 20-21 periods after the last status, the plate
# below 0.06 rad by the end of the outage; when the statuses return the ECU answers the
# first one, the timeout clears in that period and the plate climbs back to 0.4 rad.
base: ../realistic/case1.yaml
name: fault-status-silence
description: "ETC_Status not published 0.3-0.45 s: ECU silent, command timeout, limp-home, recovery"
faults:
  - {kind: stop_publishing, target: ETC_Status, start_s: 0.3, duration_s: 0.15}
