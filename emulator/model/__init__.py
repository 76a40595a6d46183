"""The throttle body's physics and its parameters: pure functions of state, input, parameters and time."""
