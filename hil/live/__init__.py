"""The live rig: ``etcs-hil monitor``'s page over any bus, and the control API of a running emulator.

``monitor`` decodes and judges the bus as ``report`` does, while the run goes on; ``server`` serves the
page, the state and the control API (HTTP and WebSocket, aiohttp); ``client`` is the scripts' side of it.
"""
