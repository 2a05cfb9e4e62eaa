"""Arms behind `client.interfaces.Arm`: `KinematicArm` (ideal, dry runs and tests) and
`FrankaArm` (a real Franka through franky-control, import-guarded). The simulated Panda is
`client.sim.SimArm`."""
