"""The ``landscape`` command line: one console script, one subcommand per job.

Every subcommand reports bad input as one line on stderr (``landscape <cmd>: error: ...``) and exits
with status 2, without a traceback; Ctrl-C exits with status 130.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

__all__ = ["CommandError", "main"]


class CommandError(Exception):
    """Bad input detected by a subcommand: printed as one line, exit status 2."""


# --- landscape simulate ---------------------------------------------------------------------------


def _add_simulate(sub: argparse._SubParsersAction) -> Callable[[argparse.Namespace], int]:
    p = sub.add_parser(
        "simulate",
        help="fly the paper's spacecraft under a simple PD controller (a check of the simulator)",
        description="Run SpacecraftAttitude-v0 from the paper's start (20° about [1, -0.5, 0.2]) under "
        "quaternion PD feedback M = -kp·sign(q0)·q_v - kd·ω, and print the attitude error over time.",
    )
    from agents.cli import positive_int

    p.add_argument("--steps", type=positive_int, default=1500, help="steps of 0.01 s (default 1500)")
    p.add_argument("--kp", type=float, default=2.0, help="attitude gain (default 2.0)")
    p.add_argument("--kd", type=float, default=2.0, help="rate gain (default 2.0)")
    return _run_simulate


def _run_simulate(args: argparse.Namespace) -> int:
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


# --- entry point -----------------------------------------------------------------------------------


def _add_inspect(sub):
    from telemetry.cli import add_inspect

    return add_inspect(sub)


def _add_recover(sub):
    from telemetry.cli import add_recover

    return add_recover(sub)


def _add_train(sub):
    from agents.cli import add_train

    return add_train(sub)


def _add_analyze(sub):
    from analysis.cli import add_analyze

    return add_analyze(sub)


def _add_study(sub):
    from landscape_study import add_study

    return add_study(sub)


_SUBCOMMANDS = [_add_study, _add_train, _add_analyze, _add_inspect, _add_recover, _add_simulate]


def _input_errors() -> tuple[type[Exception], ...]:
    """Exceptions that mean "bad input" from the packages: reported in one line, exit 2."""
    from agents.cli import UsageError
    from analysis.core import AnalysisError
    from telemetry.errors import RecordingError

    return (RecordingError, UsageError, AnalysisError)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, Callable[[argparse.Namespace], int]]]:
    parser = argparse.ArgumentParser(
        prog="landscape",
        description="rl-landscape: train ADHDP on spacecraft attitude control, record every weight "
        "and TD value to MCAP and Rerun, and look at the loss landscapes.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    handlers = {}
    for add in _SUBCOMMANDS:
        handler = add(sub)
        handlers[list(sub.choices)[-1]] = handler
    return parser, handlers


def main(argv: Sequence[str] | None = None) -> int:
    parser, handlers = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return handlers[args.command](args)
    except (CommandError, *_input_errors()) as exc:
        print(f"landscape {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"landscape {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `landscape inspect RUN | head`: the reader left, nothing is wrong
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (so the interpreter's final flush stays quiet)
        return 0


if __name__ == "__main__":
    sys.exit(main())
