# suites/conformance.yaml at 25 Hz, for real time on the VM's vcan0 (tests/vm/test_vm_conformance.py).
name: conformance-rt25
description: the conformance suite, each scenario at 25 Hz with its timing scaled to the period
tests:
  - {scenario: ../scenarios/conformance/paper_case1.yaml, name: nominal/paper-case1}
  - {scenario: ../scenarios/conformance/nominal_case1.yaml, name: nominal/realistic-case1}
  - {scenario: ../scenarios/conformance/nominal_case3.yaml, name: nominal/realistic-case3}
  - {scenario: ../scenarios/conformance/full_supply_step.yaml, name: nominal/full-supply-step}
  - {scenario: ../scenarios/conformance/tps_disagreement_above.yaml, name: edges/disagreement-above}
  - {scenario: ../scenarios/conformance/tps_disagreement_below.yaml, name: edges/disagreement-below}
  - {scenario: ../scenarios/conformance/healthy_noise.yaml, name: edges/healthy-noise}
  - {scenario: ../scenarios/conformance/tps_disagreement.yaml, name: faults/tps-disagreement}
  - {scenario: ../scenarios/conformance/status_silence.yaml, name: faults/status-silence}
  - {scenario: ../scenarios/conformance/status_counter_freeze.yaml, name: faults/status-counter-freeze}
  - {scenario: ../scenarios/conformance/hbridge_disabled.yaml, name: faults/hbridge-disabled}
  - {scenario: ../scenarios/conformance/plate_stuck.yaml, name: faults/plate-stuck}
  - {scenario: ../scenarios/conformance/supply_sag.yaml, name: faults/supply-sag}
