"""The daemon: one asyncio process that composes the pure core with the camera, MAVLink and the operator."""
