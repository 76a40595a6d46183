"""Pieces shared by the emulator, the controller and the HIL tools: errors, YAML config, data types."""
