# The conformance suite: what any firmware on the bus contract (dbc/etcs.dbc) must pass.
#   etcs-hil test suites/conformance.yaml --ecu "your-firmware -i {interface} -c {channel}"
# Every run is also judged by the bounds and the conformance checks (rejected frames,
# unanswered statuses, extra commands, commands without a status, Enable 0 with a request,
# frames outside the ECU's role); each scenario adds its expectations (expect:).
name: conformance
description: nominal tracking, every fault scenario, the fail-safe thresholds at their edges
tests:
  # nominal tracking: the paper's plant and the realistic one
  - {scenario: ../scenarios/case1.yaml, name: nominal/paper-case1}
  - {scenario: ../scenarios/conformance/nominal_case1.yaml, name: nominal/realistic-case1}
  - {scenario: ../scenarios/conformance/nominal_case3.yaml, name: nominal/realistic-case3}
  - {scenario: ../scenarios/conformance/full_supply_step.yaml, name: nominal/full-supply-step}
  # the fail-safe at its edges
  - {scenario: ../scenarios/conformance/tps_disagreement_above.yaml, name: edges/disagreement-above}
  - {scenario: ../scenarios/conformance/tps_disagreement_below.yaml, name: edges/disagreement-below}
  - {scenario: ../scenarios/conformance/healthy_noise.yaml, name: edges/healthy-noise}
  # every fault scenario, with its expectations
  - {scenario: ../scenarios/faults/tps_disagreement.yaml, name: faults/tps-disagreement}
  - {scenario: ../scenarios/faults/status_silence.yaml, name: faults/status-silence}
  - {scenario: ../scenarios/faults/status_counter_freeze.yaml, name: faults/status-counter-freeze}
  - {scenario: ../scenarios/faults/hbridge_disabled.yaml, name: faults/hbridge-disabled}
  - {scenario: ../scenarios/faults/plate_stuck.yaml, name: faults/plate-stuck}
  - {scenario: ../scenarios/faults/supply_sag.yaml, name: faults/supply-sag}
