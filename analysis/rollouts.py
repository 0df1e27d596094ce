"""Greedy flights of recorded policies: many actor weight rows × many start states at once.

What the true-cost surfaces (:mod:`analysis.truth`) and the evaluation from random start states
(:mod:`analysis.evaluation`) are made of. The recorded actor is evaluated in batch (its weights at
every grid point, on every start state's current state), its action applied without exploration
noise and without learning:

* the spacecraft (a recording of the trainer): all rows fly as one batch in the compiled
  simulator (:func:`dynamics.compiled.fly_step`, the training's own spacecraft), the task rebuilt
  from the recorded config (inertia, dt, limits, cost weights, terminal penalty);
* a user's Gymnasium environment: the recorded environment id (a registered one; never a
  ``module:`` id, which would import code) and kwargs, in a gymnasium vector environment, one env
  per (weight row, start); start states are the environment's own resets with seeds
  ``seed, seed + 1, …`` (an environment cannot be set to an arbitrary recorded observation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from analysis.errors import AnalysisError
from analysis.networks import MLPSpec
from dynamics import AttitudeTask
from dynamics.compiled import fly_step, task_constants
from telemetry import Recording

#: A flight's horizon by default: until the discount γ^t falls below this (or the episode ends).
DISCOUNT_FLOOR = 1e-3


@dataclass
class Flights:
    """The outcome of G × S greedy flights (weight row g, start s); every array is (G, S, …).

    ``cost``: the discounted cost Σ_t γ^t c_t over the horizon (for reward objectives, minus the
    discounted return: lower is better); ``steps``: the steps flown; ``terminated``: ended by the
    environment's termination; ``saturated``: the share of torque components at the saturation
    threshold (spacecraft only, else NaN); ``final``: the last state (observation)."""

    cost: np.ndarray
    steps: np.ndarray
    terminated: np.ndarray
    saturated: np.ndarray
    final: np.ndarray
    visited: list | None = None  # with visits=True, G = 1: [(states (S, obs), discount (S,))] per step


def horizon_of(gamma: float, episode_limit: int, horizon: int | None = None) -> int:
    """The steps a flight lasts: ``horizon`` if given, else until γ^t < :data:`DISCOUNT_FLOOR`, at
    most the episode's limit."""
    if horizon is not None:
        if horizon < 1:
            raise AnalysisError(f"the horizon must be a positive number of steps, got {horizon}")
        return int(min(horizon, episode_limit))
    if gamma >= 1.0:
        return int(episode_limit)
    if gamma <= 0.0:
        return 1
    return int(min(episode_limit, math.ceil(math.log(DISCOUNT_FLOOR) / math.log(gamma))))


def recorded_task(recording: Recording) -> AttitudeTask:
    """The spacecraft's :class:`dynamics.AttitudeTask` as the trainer recorded it."""
    task = dict((recording.config or {}).get("task") or {})
    known = AttitudeTask.__dataclass_fields__
    try:
        return AttitudeTask(**{k: v for k, v in task.items() if k in known})
    except (TypeError, ValueError) as exc:
        raise AnalysisError(f"{recording.path}: the recorded task is not a spacecraft's ({exc})") from None


def _actions(actor, weights: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
    """The actor rows ``weights`` (G, D) on their own states (G, S, obs): (G, S, act)."""
    with torch.no_grad():
        if isinstance(actor, MLPSpec):  # a plain MLP takes one set of states per row
            return actor.forward(weights, states)
        return torch.cat([actor.forward(weights[g : g + 1], states[g : g + 1]) for g in range(len(weights))])


def fly_spacecraft(
    actor,
    weights: torch.Tensor,
    starts: np.ndarray,
    task: AttitudeTask,
    *,
    gamma: float,
    horizon: int,
    saturation_threshold: float = 0.99,
    visits: bool = False,
) -> Flights:
    """Greedy flights of the actor rows ``weights`` (G, D) from every start state ``starts`` (S, 7)
    over ``horizon`` steps (fewer where a flight terminates or the episode's limit comes first), in
    the precision of ``weights``. ``visits``: keep the states each flight visits and their discounts
    (one weight row only), for the deterministic policy gradient of :mod:`analysis.truth`."""
    g, s = len(weights), len(starts)
    if visits and g != 1:
        raise AnalysisError("visited states are kept for one weight row only")
    sim = task_constants(task, saturation_threshold, as_python=False)
    x = np.tile(np.asarray(starts, np.float64), (g, 1))  # row g * s + i: start i of weight row g
    steps = np.zeros(g * s, np.int64)
    alive = np.ones(g * s, bool)
    weight = np.ones(g * s)
    outcome = np.zeros((g * s, 3))
    terminated = np.zeros(g * s, bool)
    visited = [] if visits else None
    limit = min(horizon, task.max_steps)
    for _ in range(limit):
        states = torch.as_tensor(x.reshape(g, s, 7), dtype=weights.dtype, device=weights.device)
        if visited is not None:
            visited.append((x.copy(), np.where(alive, weight, 0.0)))
        torque = _actions(actor, weights, states).double().cpu().numpy().reshape(g * s, -1)
        if not np.isfinite(torque[alive]).all():
            raise AnalysisError("the actor gives a non-finite torque on a flight")
        was = alive.copy()
        torque = np.ascontiguousarray(torque)
        left = fly_step(x, torque, sim, steps, task.max_steps, alive, weight, gamma, outcome)
        # a row that stopped before its episode's limit terminated
        terminated |= was & ~alive & (steps < task.max_steps)
        if left == 0:
            break
    saturated = outcome[:, 2] / np.maximum(3 * outcome[:, 1], 1)
    return Flights(
        cost=outcome[:, 0].reshape(g, s),
        steps=steps.reshape(g, s),
        terminated=terminated.reshape(g, s),
        saturated=saturated.reshape(g, s),
        final=x.reshape(g, s, 7),
        visited=visited,
    )


# --- a user's Gymnasium environment ------------------------------------------------------------


@dataclass(frozen=True)
class RecordedEnv:
    """The Gymnasium environment a run was recorded on: a registered id and its kwargs."""

    id: str
    kwargs: dict
    action_scale: np.ndarray  # a_env = a · scale + bias
    action_bias: np.ndarray

    @classmethod
    def of(cls, recording: Recording) -> RecordedEnv:
        """The recorded environment, refused in one line where there is none or it is not registered."""
        import gymnasium as gym

        env = (recording.config or {}).get("env")
        if not isinstance(env, dict) or not isinstance(env.get("id"), str):
            raise AnalysisError(
                f"{recording.path}: the recording does not state its environment (record with "
                "ActorCriticRecorder(..., env_id=...) or the SB3 callback), so its policies cannot be flown"
            )
        env_id, kwargs = env["id"], env.get("kwargs") or {}
        if not isinstance(kwargs, dict):
            raise AnalysisError(f"{recording.path}: the recorded environment's kwargs are not an object")
        if ":" in env_id or env_id not in gym.registry:
            raise AnalysisError(
                f"{recording.path}: the recorded environment {env_id[:80]!r} is not registered with "
                "gymnasium in this Python (import the package that registers it, or pass a registered id)"
            )
        scale, bias = (np.asarray(env.get(k, 1.0 if k == "action_scale" else 0.0), np.float64)
                       for k in ("action_scale", "action_bias"))  # fmt: skip
        return cls(env_id, dict(kwargs), scale, bias)


def fly_gym(
    actor,
    weights: torch.Tensor,
    env: RecordedEnv,
    seeds: list[int],
    *,
    gamma: float,
    horizon: int,
    objective: str,
    visits: bool = False,
) -> tuple[Flights, np.ndarray]:
    """Greedy flights of the actor rows ``weights`` (G, D) in ``env`` from its resets with ``seeds``
    (S), every row from the same S starts, in a synchronous vector environment of G × S envs.
    Actions are clipped to the action space. Returns the flights and the start observations (S, obs)."""
    import gymnasium as gym

    g, s = len(weights), len(seeds)
    if visits and g != 1:
        raise AnalysisError("visited states are kept for one weight row only")
    visited = [] if visits else None
    try:
        envs = gym.make_vec(env.id, num_envs=g * s, vectorization_mode="sync", **env.kwargs)
    except Exception as exc:  # the environment's own constructor: one line whatever it raises
        raise AnalysisError(f"cannot make the recorded environment {env.id!r}: {exc}") from None
    try:
        low, high = envs.single_action_space.low, envs.single_action_space.high
        obs, _ = envs.reset(seed=[int(seeds[i % s]) for i in range(g * s)])
        starts = np.asarray(obs[:s], dtype=np.float64)
        sign = -1.0 if objective == "reward" else 1.0
        total = np.zeros(g * s)
        steps = np.zeros(g * s, np.int64)
        alive = np.ones(g * s, bool)
        terminated = np.zeros(g * s, bool)
        final = np.array(obs, dtype=np.float64)
        discount = 1.0
        for _ in range(horizon):
            states = torch.as_tensor(obs.reshape(g, s, -1), dtype=weights.dtype, device=weights.device)
            if visited is not None:
                visited.append((np.array(obs, dtype=np.float64), np.where(alive, discount, 0.0)))
            actions = _actions(actor, weights, states).double().cpu().numpy().reshape(g * s, -1)
            actions = np.clip(actions * env.action_scale + env.action_bias, low, high)
            actions = actions.astype(envs.single_action_space.dtype)
            obs, reward, term, trunc, _ = envs.step(actions.reshape(envs.action_space.shape))
            total[alive] += discount * sign * np.asarray(reward, dtype=np.float64)[alive]
            steps[alive] += 1
            terminated |= alive & term
            final[alive] = np.asarray(obs, dtype=np.float64)[alive]
            alive &= ~(term | trunc)
            discount *= gamma
            if not alive.any():
                break
    finally:
        envs.close()
    flights = Flights(
        cost=total.reshape(g, s),
        steps=steps.reshape(g, s),
        terminated=terminated.reshape(g, s),
        saturated=np.full((g, s), np.nan),
        final=final.reshape(g, s, -1),
        visited=visited,
    )
    return flights, starts
