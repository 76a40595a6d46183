"""Closing the loop: offline simulation, runs over the bus, metrics, reports, the etcs-hil CLI."""
