"""What a run is judged by beyond the bounds: the ECU's conformance to the contract, and a scenario's expectations."""
