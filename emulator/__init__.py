"""The emulated electronic throttle body: plant model, scenario player and bus node."""
