"""The outside world: session files, simulation, video and CAMSHIFT tracking (and, later, devices)."""
