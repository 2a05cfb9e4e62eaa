"""Contact-force check on the simulated arm: scripted policies that keep pressing into the
spatula task's pan floor or slide into its wall, run through the safety layer, measured by the
TRUE MuJoCo contact force of every 2 ms physics step (not the arm's filtered estimate; the tool's
contacts plus any of the links', hand's and fingers' with the world), with the
contact limits on and off. `tests/test_contact_safety.py` asserts on it; run it for the figures:

    python -m client.sim.contact_check          # a table (add --json)
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

import numpy as np

Policy = Callable[[object], np.ndarray]


def press_down(step_m: float) -> Policy:
    """Straight down into the pan floor, `step_m` per control step."""
    return lambda task: np.array([0.0, 0.0, -step_m, 0.0, 0.0, 0.0])


def into_wall(step_m: float) -> Policy:
    """Down into the pan to 2.5 cm above its hidden floor, then sideways into the front wall."""

    def policy(task) -> np.ndarray:
        z = task.arm.state().ee_pose[2, 3]
        if z > task.hidden["floor_z"] + 0.025:
            return np.array([0.0, 0.0, -0.004, 0.0, 0.0, 0.0])
        return np.array([0.0, -step_m, 0.0, 0.0, 0.0, 0.0])

    return policy


def drive(policy: Policy, config=None, steps: int = 120, seed: int = 0) -> dict:
    """Run `policy(task) -> (6,)` at 30 Hz through the safety layer (`config`: a SafetyConfig,
    default limits when None) on the spatula task; forces in newtons."""
    from client.safety import SafetyLayer
    from client.sim.tasks import make_task

    task = make_task("spatula", render_size=None)
    task.reset(seed)
    forces: list[float] = []
    task.sim.step_hooks.append(lambda sim: forces.append(sim.tool_force_n + sim.robot_force_n))
    layer = SafetyLayer(task.arm, task.clock, config, tool=task.arm.tool)
    dt = 1.0 / task.arm.control_rate_hz
    first_contact = None
    try:
        for k in range(steps):
            layer.step(policy(task))
            task.clock.sleep_until((k + 1) * dt)
            if first_contact is None and max(forces, default=0.0) > 1.0:
                first_contact = len(forces)
        f = np.asarray(forces)
        if first_contact is None:
            raise RuntimeError("the policy never touched anything")
        settle = first_contact + round(0.3 / task.sim.dt)  # 0.3 s after the first touch
        settled = f[settle:]
        return {
            "peak_n": round(float(f.max()), 1),
            "settled_peak_n": round(float(settled.max()), 1),
            "settled_p95_n": round(float(np.quantile(settled, 0.95)), 1),
            "final_n": round(float(forces[-1]), 1),
            "interventions": dict(layer.interventions),
        }
    finally:
        task.close()


CASES: dict[str, tuple[Policy, int]] = {
    "press 2 mm/step": (press_down(0.002), 120),
    "press 10 mm/step": (press_down(0.010), 120),
    "wall 2 mm/step": (into_wall(0.002), 200),
    "wall 10 mm/step": (into_wall(0.010), 200),
}


def main(argv: list[str] | None = None) -> int:
    import logging

    from client.safety import SafetyConfig

    parser = argparse.ArgumentParser(prog="python -m client.sim.contact_check")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    limits = SafetyConfig()
    out = {}
    for name, (policy, steps) in CASES.items():
        out[name] = {
            "limited": drive(policy, limits, steps),
            "unlimited": drive(policy, limits.without_contact_limits(), steps),
        }
    if args.json:
        print(json.dumps({"limit_n": limits.max_contact_force_n, "cases": out}, indent=2))
        return 0
    soft, hard = limits.max_contact_force_n, limits.hard_contact_force_n
    print(f"true contact force, N; limit {soft:.0f} N (hard {hard:.0f} N)")
    head = ("policy", "peak", "p95 settled", "final", "no limits: peak", "p95")
    widths = (-18, 7, 12, 7, 16, 7)
    cells = [f"{h:<{-w}s}" if w < 0 else f"{h:>{w}s}" for h, w in zip(head, widths, strict=True)]
    print(" ".join(cells[:4]) + " | " + " ".join(cells[4:]))
    for name, r in out.items():
        a, b = r["limited"], r["unlimited"]
        print(
            f"{name:18s} {a['peak_n']:7.1f} {a['settled_p95_n']:12.1f} {a['final_n']:7.1f} | "
            f"{b['peak_n']:16.1f} {b['settled_p95_n']:7.1f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
