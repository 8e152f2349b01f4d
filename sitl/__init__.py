"""sitl: the simulator (truth trajectories, sensor models, camera rendering, emulated autopilot).

The truth side imports only companion.frames and companion.earth; companion never imports sitl.
"""
