# The conformance suite at 25 Hz, for real time inside the software-emulated VM
# (tests/vm/suites/conformance_rt25.yaml; README.md there says why 25 Hz and how the
# expectations scale). Paper case 1: case1_rt25.yaml (a 0.4 s hold, then the step).
base: ../case1_rt25.yaml
name: vm-conformance-paper-case1
description: "paper 4.1 at 25 Hz after a 0.4 s hold, for real time inside the VM"
duration_s: 1.2
