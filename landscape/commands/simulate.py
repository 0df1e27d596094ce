"""`landscape simulate`: fly the paper's spacecraft under PD control (a check of the simulator)."""

from __future__ import annotations

import argparse

from landscape.args import positive_int


def add_simulate(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "simulate",
        help="fly the paper's spacecraft under a simple PD controller (a check of the simulator)",
        description="Run SpacecraftAttitude-v0 from the paper's start (20° about [1, -0.5, 0.2]) under "
        "quaternion PD feedback M = -kp·sign(q0)·q_v - kd·ω, and print the attitude error over time.",
    )
    p.add_argument("--steps", type=positive_int, default=1500, help="steps of 0.01 s (default 1500)")
    p.add_argument("--kp", type=float, default=2.0, help="attitude gain (default 2.0)")
    p.add_argument("--kd", type=float, default=2.0, help="rate gain (default 2.0)")
    return run_simulate


def run_simulate(args: argparse.Namespace) -> int:
    import numpy as np

    from dynamics import SpacecraftAttitudeEnv

    env = SpacecraftAttitudeEnv(max_steps=args.steps)
    obs, info = env.reset()
    total_cost = 0.0
    print(f"{'t [s]':>7} {'error [deg]':>12} {'|ω| [rad/s]':>12} {'|M| [N·m]':>10}")
    print(f"{0.0:7.2f} {np.rad2deg(info['attitude_error']):12.4f} {0.0:12.5f} {0.0:10.4f}")
    report_every = max(1, args.steps // 10)
    for step in range(1, args.steps + 1):
        q, omega = obs[:4], obs[4:]
        torque = -args.kp * np.sign(q[0]) * q[1:] - args.kd * omega
        obs, reward, terminated, truncated, info = env.step(torque)
        total_cost -= reward
        if step % report_every == 0 or terminated or truncated:
            print(
                f"{step * env.task.dt:7.2f} {np.rad2deg(info['attitude_error']):12.4f} "
                f"{np.linalg.norm(obs[4:]):12.5f} {np.linalg.norm(info['applied_torque']):10.4f}"
            )
        if terminated or truncated:
            break
    outcome = "terminated" if terminated else "ran to the end"
    print(f"{outcome} after {step} steps; total cost {total_cost:.3f}")
    return 0
