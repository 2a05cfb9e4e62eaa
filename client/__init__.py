"""The robot side (no torch): sources, the streaming client, the quasi open-loop executor, the
safety layer with Panda IK, arms and the `ht-client` command. See docs/client.md.

interfaces (seams) -> sources/ (capture) -> stream (WebSocket) -> executor (timing)
-> safety (clamps, IK, watchdog) -> arms/ (kinematic, franka) or sim/ (MuJoCo)
"""
