"""What a run is judged by beyond the bounds: the ECU's conformance to the contract, and a scenario's expectations."""

#: The checks ``--fail-on`` may make gate (:mod:`hil.results.verdict`): here, so that building the
#: command line's parsers imports no numpy.
OPTIONAL_CHECKS = ("command_timeouts", "rejected_frames", "cycle_times", "clock")
