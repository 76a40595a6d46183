"""Testing a firmware under test: its process, the suites it runs, and the report of a suite (``etcs-hil test``)."""
