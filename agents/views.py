"""How a training run's own ``.rrd`` opens: the grouped plots the trainers hand the recorder.

telemetry lays out whatever it is told (:class:`telemetry.layout.RunViews`); what the recorded fields
mean - which belong together, which limits to draw - is known here. Row by row: the state and the
applied action (with its limits), the critic's TD error beside its target and value, then the
per-episode summaries and the weight norms.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from telemetry.layout import Plot, PlotRow, RunViews, norm_entity

#: The critic's per-step quantities, drawn together (the TD error is the gap of the other two).
_TD = ("train/td_error", "train/td_target", "train/critic_value")
_TD_NAMES = {
    "train/td_error": ("TD error e",),
    "train/td_target": ("TD target y",),
    "train/critic_value": ("critic value J",),
}
_EPISODE_TD = ("episodes/mean_abs_td", "episodes/mean_td", "episodes/std_td")
_EPISODE_TD_NAMES = {
    "episodes/mean_abs_td": ("mean |e|",),
    "episodes/mean_td": ("mean e",),
    "episodes/std_td": ("std e",),
}


def _limits(name: str, low: float, high: float) -> tuple[tuple[str, float], ...]:
    return ((f"{name} {high:+g}", high), (f"{name} {low:+g}", low))


def _norms(networks: Sequence[str]) -> tuple[Plot, dict[str, tuple[str, ...]]]:
    norms = tuple(norm_entity(n) for n in networks)
    return Plot("Weight norms ‖w‖", norms), {norm_entity(n): (f"‖{n}‖",) for n in networks}


def adhdp_views(max_torque: float, networks: Sequence[str], evaluation_steps: int | None = None) -> RunViews:
    """The layout of a ``landscape train`` run (the fields of :data:`agents.train.TRAIN_FIELDS` and
    ``EPISODE_FIELDS``, and with ``evaluation_steps`` (the evaluation episode's longest length) those
    of ``EVALUATION_FIELDS``, drawn over the last that many steps): the state split into quaternion
    and angular velocity (their scales differ by orders of magnitude), the torque with its
    ±``max_torque`` limit."""
    weights, weight_names = _norms(networks)
    rows = (
        PlotRow(
            "Attitude and torque",
            (
                Plot("Quaternion q", ("train/state/quaternion",)),
                Plot("Angular velocity ω [rad/s]", ("train/state/angular_velocity",)),
                Plot(
                    f"Control torque [N·m], limit ±{max_torque:g}",
                    ("train/action",),
                    _limits("limit", -max_torque, max_torque),
                ),
            ),
        ),
        PlotRow(
            "Critic and cost",
            (
                Plot("TD error, TD target and critic value", _TD),
                Plot("Cost per step", ("train/cost", "train/scaled_cost")),
                Plot("Attitude error [rad]", ("train/attitude_error",)),
            ),
        ),
        PlotRow(
            "Per episode and weights",
            (
                Plot("Episode TD error", _EPISODE_TD),
                Plot("Episode total cost", ("episodes/total_cost",)),
                Plot(
                    "Episode end: error [rad], saturation",
                    ("episodes/final_attitude_error", "episodes/saturation_fraction"),
                ),
                weights,
            ),
        ),
    )
    evaluation_row = PlotRow(
        "Greedy evaluation after training (no noise, no learning)",
        (
            Plot("Evaluation: quaternion q", ("evaluation/state/quaternion",), window=evaluation_steps),
            Plot(
                "Evaluation: angular velocity ω [rad/s]",
                ("evaluation/state/angular_velocity",),
                window=evaluation_steps,
            ),
            Plot(
                f"Evaluation: torque [N·m], limit ±{max_torque:g}",
                ("evaluation/action",),
                _limits("limit", -max_torque, max_torque),
                window=evaluation_steps,
            ),
            Plot("Evaluation: attitude error [rad]", ("evaluation/attitude_error",), window=evaluation_steps),
        ),
    )
    evaluation = evaluation_steps is not None
    if evaluation:
        rows += (evaluation_row,)
    evaluation_names = {
        "evaluation/state/quaternion": ("q0", "q1", "q2", "q3"),
        "evaluation/state/angular_velocity": ("ω1", "ω2", "ω3"),
        "evaluation/action": ("M1", "M2", "M3"),
        "evaluation/attitude_error": ("attitude error [rad]",),
    }
    names = {
        **(evaluation_names if evaluation else {}),
        "train/state/quaternion": ("q0", "q1", "q2", "q3"),
        "train/state/angular_velocity": ("ω1", "ω2", "ω3"),
        "train/action": ("M1", "M2", "M3"),
        "train/cost": ("cost c",),
        "train/scaled_cost": ("scaled cost c/α",),
        "train/attitude_error": ("attitude error [rad]",),
        "episodes/total_cost": ("total cost",),
        "episodes/final_attitude_error": ("final attitude error [rad]",),
        "episodes/saturation_fraction": ("saturated share of steps",),
        **_TD_NAMES,
        **_EPISODE_TD_NAMES,
        **weight_names,
    }
    state_parts = {"quaternion": (0, 4), "angular_velocity": (4, 7)}
    parts = {"train/state": state_parts} | ({"evaluation/state": state_parts} if evaluation else {})
    return RunViews(rows, parts=parts, names=names)


def actor_critic_views(networks: Sequence[str], action_space, objective: str) -> RunViews:
    """The layout of an :class:`agents.ActorCriticRecorder` run: state, action (with the action
    space's bounds when they are the same finite pair for every element), reward, the critic's TD
    quantities, episode summaries and weight norms."""
    weights, weight_names = _norms(networks)
    low, high = np.asarray(action_space.low, float).ravel(), np.asarray(action_space.high, float).ravel()
    bounded = np.isfinite(low).all() and np.isfinite(high).all() and np.ptp(low) == 0 and np.ptp(high) == 0
    lines = _limits("bound", float(low[0]), float(high[0])) if bounded else ()
    per_step = "Reward" if objective == "reward" else "Cost (recorded as reward)"
    rows = (
        PlotRow(
            "Transitions",
            (
                Plot("State s", ("train/state",)),
                Plot("Action a", ("train/action",), lines),
                Plot(f"{per_step} per step", ("train/reward",)),
            ),
        ),
        PlotRow("Critic", (Plot("TD error, TD target and critic value", _TD), weights)),
        PlotRow(
            "Per episode",
            (
                Plot("Episode total reward", ("episodes/total_reward",)),
                Plot("Episode TD error", _EPISODE_TD),
                Plot("Episode length [steps]", ("episodes/steps",)),
            ),
        ),
    )
    names = {"episodes/total_reward": ("total reward",), "episodes/steps": ("steps",)}
    return RunViews(rows, names={**names, **_TD_NAMES, **_EPISODE_TD_NAMES, **weight_names})


__all__ = ["actor_critic_views", "adhdp_views"]
