"""Reference ECU firmware: ABLF, QLF and PID throttle position control over the bus contract.

Never imports :mod:`emulator`: the ECU knows the throttle only through the DBC.
"""
