"""The combined spacecraft of the paper (Section 3.1-3.2) as a Gymnasium environment.

:class:`SpacecraftBatch` steps K independent spacecraft at once (the form training uses);
:class:`SpacecraftAttitudeEnv` is the single-spacecraft Gymnasium env built on it, so both share
one implementation of the physics, the cost and the termination rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from dynamics.rigid_body import attitude_error, axis_angle_quaternion, rk4_step, rk4_step_single

__all__ = [
    "ACTION_DIM",
    "PAPER_INERTIA",
    "STATE_DIM",
    "AttitudeTask",
    "SpacecraftAttitudeEnv",
    "SpacecraftBatch",
    "attitude_cost",
    "default_start",
    "random_starts",
]

#: Sizes of the observation ``[q0, q1, q2, q3, ω1, ω2, ω3]`` and of the torque action.
STATE_DIM = 7
ACTION_DIM = 3

#: The inertia matrix of the combined spacecraft (kg·m², paper Section 3.2, "Common simulation setup").
PAPER_INERTIA = np.array([[1.0, 0.02, 0.02], [0.02, 0.8, 0.03], [0.02, 0.03, 0.9]])

#: Up to this many spacecraft, a batch steps row by row on Python floats (faster than numpy there;
#: measured: the float path wins for 1 and 2 spacecraft, numpy's quadratic form from about 4).
SCALAR_PATH_MAX_ENVS = 2

#: The paper's start: a 20° rotation about [1.0, -0.5, 0.2], at rest.
DEFAULT_START_AXIS = np.array([1.0, -0.5, 0.2])
DEFAULT_START_ANGLE = np.deg2rad(20.0)


def default_start() -> tuple[np.ndarray, np.ndarray]:
    """The paper's initial attitude quaternion and (zero) angular velocity."""
    return axis_angle_quaternion(DEFAULT_START_AXIS, DEFAULT_START_ANGLE), np.zeros(3)


def check_start_bounds(max_angle: float, max_rate: float) -> None:
    """Refuse bounds of :func:`random_starts` outside [0, π] rad and [0, ∞) rad/s."""
    if not (0.0 <= max_angle <= np.pi and max_rate >= 0.0):
        raise ValueError(f"max_angle must be in [0, pi] and max_rate >= 0, got {max_angle!r}, {max_rate!r}")


def random_starts(
    rng: np.random.Generator, n: int, max_angle: float, max_rate: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` random start states: rotations about uniformly random axes by angles uniform in
    [0, ``max_angle``] (rad), and body rates of uniformly random direction and magnitude uniform in
    [0, ``max_rate``] (rad/s). Returns the quaternions (n, 4), the rates (n, 3) and the angles (n,)."""
    check_start_bounds(max_angle, max_rate)
    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, max_angle, n)
    q = np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axes], axis=1)
    directions = rng.standard_normal((n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    rates = directions * rng.uniform(0.0, max_rate, n)[:, None]
    return q, rates, angles


def attitude_cost(
    q: np.ndarray, omega: np.ndarray, torque: np.ndarray, k_att: float, k_rate: float, k_torque: float
) -> np.ndarray:
    """Paper's per-step cost ``k_att (1 - q0²) + k_rate ‖ω‖² + k_torque ‖M‖²`` (batched, shape (K,)).

    ``1 - q0² = sin²(θ/2)`` is the same for ``q`` and ``-q``.
    """
    return (  # vecdot for the squared norms: a fraction of np.sum's call overhead on small arrays
        k_att * (1.0 - q[..., 0] ** 2)
        + k_rate * np.vecdot(omega, omega)
        + k_torque * np.vecdot(torque, torque)
    )


@dataclass(frozen=True)
class AttitudeTask:
    """Physical and task parameters; the defaults are the paper's common simulation setup.

    Attributes:
        inertia: 3×3 symmetric positive-definite inertia matrix (kg·m²). Unknown to the learner.
        dt: integration step and control period (s); torque is held constant over a step.
        max_steps: steps per episode before truncation (5000 × 0.01 s = 50 s).
        max_torque: actuator limit per axis (N·m); actions are clipped to ±max_torque.
        k_att, k_rate, k_torque: cost weights on ``1 - q0²``, ``‖ω‖²`` and ``‖M‖²``.
        attitude_limit: attitude error (rad) above which the episode terminates.
        rate_limit: ‖ω‖ (rad/s) above which the episode terminates.
        terminal_penalty: added to the cost of the step that terminates.
    """

    inertia: np.ndarray = field(default_factory=lambda: PAPER_INERTIA.copy())
    dt: float = 0.01
    max_steps: int = 5000
    max_torque: float = 0.5
    k_att: float = 20.0
    k_rate: float = 2.0
    k_torque: float = 0.1
    attitude_limit: float = 2.8
    rate_limit: float = 8.0
    terminal_penalty: float = 300.0

    def __post_init__(self) -> None:
        inertia = np.array(self.inertia, dtype=np.float64)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ValueError(f"inertia must be a finite 3x3 matrix, got shape {inertia.shape}")
        if not np.allclose(inertia, inertia.T, rtol=1e-12, atol=1e-12):
            raise ValueError("inertia must be symmetric")
        if np.linalg.eigvalsh(inertia).min() <= 0:
            raise ValueError("inertia must be positive definite")
        inertia.setflags(write=False)
        object.__setattr__(self, "inertia", inertia)
        for name in ("dt", "max_torque", "attitude_limit", "rate_limit"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("k_att", "k_rate", "k_torque", "terminal_penalty"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {self.max_steps!r}")


def _as_start(value: Any, size: int, name: str, count: int) -> np.ndarray:
    """Broadcast a start attitude or rate to ``(count, size)`` float64, refusing bad values."""
    arr = np.array(value, dtype=np.float64)
    if arr.shape == (size,):
        arr = np.broadcast_to(arr, (count, size)).copy()
    if arr.shape != (count, size):
        raise ValueError(f"{name} must have shape ({size},) or ({count}, {size}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


class SpacecraftBatch:
    """K independent spacecraft stepped together, with the same semantics as
    :class:`SpacecraftAttitudeEnv` row by row (see its docstring for spaces, cost and termination).

    There is no auto-reset: after a row terminates or truncates, ``reset(mask=...)`` it before
    stepping it again (stepping a finished row raises ``ValueError``).

    Up to :data:`SCALAR_PATH_MAX_ENVS` rows are stepped on plain floats, more with numpy, which sums
    in another order (the last bit apart). ``per_row=True`` steps every row on the float path, as a
    batch of one steps it, so that each row's numbers do not depend on the batch it is in.
    """

    def __init__(self, num_envs: int, task: AttitudeTask | None = None, *, per_row: bool = False) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.per_row = per_row
        self.task = task if task is not None else AttitudeTask()
        self._inertia = np.array(self.task.inertia)
        self._inertia_rows = self._inertia.tolist()
        self._inertia_inv_rows = np.linalg.inv(self._inertia).tolist()  # the float path's J⁻¹
        self.q = np.zeros((self.num_envs, 4))
        self.omega = np.zeros((self.num_envs, 3))
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.done = np.ones(self.num_envs, dtype=bool)

    def select(self, rows) -> SpacecraftBatch:
        """A batch of just the spacecraft ``rows`` (in that order), each in its current state."""
        rows = np.asarray(rows, dtype=np.int64)
        out = SpacecraftBatch(len(rows), self.task, per_row=self.per_row)
        out.q, out.omega = self.q[rows].copy(), self.omega[rows].copy()
        out.steps, out.done = self.steps[rows].copy(), self.done[rows].copy()
        return out

    def observation(self) -> np.ndarray:
        """Current observations ``[q0, q1, q2, q3, ω1, ω2, ω3]``, shape (K, 7), a fresh copy."""
        return np.concatenate([self.q, self.omega], axis=1)

    def reset(
        self,
        attitude: Any = None,
        angular_velocity: Any = None,
        mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """Reset the rows selected by ``mask`` (default: all) and return all observations.

        ``attitude`` (shape (4,) or (K, 4), normalised here) and ``angular_velocity`` (rad/s) default
        to the paper's start. Rows outside ``mask`` keep their state.
        """
        rows = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if rows.shape != (self.num_envs,):
            raise ValueError(f"mask must have shape ({self.num_envs},), got {rows.shape}")
        q_start, omega_start = default_start()
        q = _as_start(q_start if attitude is None else attitude, 4, "attitude", self.num_envs)
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms < 1e-12):
            raise ValueError(f"attitude quaternion must be non-zero, got {attitude!r}")
        omega = _as_start(
            omega_start if angular_velocity is None else angular_velocity,
            3,
            "angular_velocity",
            self.num_envs,
        )
        self.q[rows] = (q / norms[:, None])[rows]
        self.omega[rows] = omega[rows]
        self.steps[rows] = 0
        self.done[rows] = False
        return self.observation()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply torques ``actions`` (K, 3) for one ``dt``.

        Returns ``(obs, cost, terminated, truncated, info)``; ``info`` holds per-row arrays
        ``cost``, ``penalty``, ``attitude_error`` (rad) and ``applied_torque`` (clipped, N·m).
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, 3):
            raise ValueError(f"actions must have shape ({self.num_envs}, 3), got {actions.shape}")
        finite = np.isfinite(actions)
        if not finite.all():
            bad = np.flatnonzero(~finite.all(axis=1)).tolist()
            raise ValueError(f"actions must be finite; non-finite torque in rows {bad}")
        if self.done.any():
            raise ValueError(
                f"rows {np.flatnonzero(self.done).tolist()} are finished or never reset: reset them first"
            )
        task = self.task
        # minimum/maximum, not np.clip: the same values at a fraction of the call overhead
        torque = np.minimum(np.maximum(actions, -task.max_torque), task.max_torque)
        if self.per_row or self.num_envs <= SCALAR_PATH_MAX_ENVS:
            # Float arithmetic beats numpy's per-call overhead for one or two spacecraft.
            states = [
                rk4_step_single(q + w, m, task.dt, self._inertia_rows, self._inertia_inv_rows)
                for q, w, m in zip(self.q.tolist(), self.omega.tolist(), torque.tolist())
            ]
            arr = np.array(states)
            self.q, self.omega = arr[:, :4], arr[:, 4:]
            # libm's atan2, as the compiled pass calls it: numpy's SIMD atan2 (AVX-512 builds) may
            # round the last bit differently
            error = np.array([2.0 * math.atan2(math.sqrt(q1 * q1 + q2 * q2 + q3 * q3), abs(q0))
                              for q0, q1, q2, q3, *_ in states])  # fmt: skip
        else:
            self.q, self.omega = rk4_step(self.q, self.omega, torque, task.dt, self._inertia)
            error = attitude_error(self.q)
        self.steps += 1
        rate_sq = np.vecdot(self.omega, self.omega)
        terminated = (error > task.attitude_limit) | (rate_sq > task.rate_limit * task.rate_limit)
        truncated = ~terminated & (self.steps >= task.max_steps)
        penalty = terminated * task.terminal_penalty
        cost = attitude_cost(self.q, self.omega, torque, task.k_att, task.k_rate, task.k_torque) + penalty
        self.done = terminated | truncated
        info = {"cost": cost, "penalty": penalty, "attitude_error": error, "applied_torque": torque}
        return self.observation(), cost, terminated, truncated, info


class SpacecraftAttitudeEnv(gym.Env):
    """Attitude stabilisation of a rigid combined spacecraft with unknown inertia (ADR post-capture).

    A single rigid body (servicer + captured target, joints locked) is driven by a body torque M.
    Dynamics ``J ω̇ = M − ω × (J ω)``, kinematics ``q̇ = ½ q ⊗ [0, ω]``, integrated by RK4 with the
    torque held constant over each step of ``dt`` seconds; the quaternion is renormalised each step.
    The inertia J is used only to simulate; the learner never sees it.

    ## Action space
    ``Box(-max_torque, max_torque, (3,), float64)``: body torque in N·m. Values outside the box are
    clipped before they are applied; a non-finite action or one of the wrong shape raises
    ``ValueError`` (a NaN is never integrated).

    ## Observation space
    ``Box((7,), float64)``: ``[q0, q1, q2, q3, ω1, ω2, ω3]``, the unit attitude quaternion
    (scalar first, body relative to inertial; |q_i| ≤ 1) and the body rates in rad/s (unbounded).

    ## Cost and reward
    ``c_t = k_att (1 − q0²) + k_rate ‖ω‖² + k_torque ‖M‖²`` evaluated on the state the step reaches
    and the applied (clipped) torque; plus ``terminal_penalty`` on the step that terminates.
    ``reward = −c_t``. ``info`` holds ``cost``, ``penalty``, ``attitude_error`` (rad, ``2 acos|q0|``)
    and ``applied_torque``.

    ## Starting state
    The paper's: a 20° rotation about the axis [1.0, −0.5, 0.2], zero angular velocity. Another start
    is given by ``reset(options={"attitude": q, "angular_velocity": ω})`` (q is normalised; a zero,
    non-finite or wrongly shaped q or ω raises ``ValueError``). With ``start_max_angle`` (rad; beyond
    the paper's protocol) every reset without those options draws a random start from
    ``self.np_random``: :func:`random_starts`, a uniformly random axis and an angle up to
    ``start_max_angle``, body rates up to ``start_max_rate`` (rad/s).

    ## Episode end
    *Termination*: the attitude error exceeds ``attitude_limit`` rad or ‖ω‖ exceeds ``rate_limit``
    rad/s. *Truncation*: ``max_steps`` steps without termination.

    ## Arguments
    ``inertia`` (3×3, default the paper's), ``dt=0.01``, ``max_steps=5000``, ``max_torque=0.5``,
    ``k_att=20.0``, ``k_rate=2.0``, ``k_torque=0.1``, ``attitude_limit=2.8``, ``rate_limit=8.0``,
    ``terminal_penalty=300.0``; see :class:`AttitudeTask`. ``start_max_angle=None`` (the paper's start)
    and ``start_max_rate=0.0``: random starts, above.

    Registered as ``SpacecraftAttitude-v0``: ``gymnasium.make("SpacecraftAttitude-v0", dt=0.02)``.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (Gymnasium's convention)

    def __init__(
        self, start_max_angle: float | None = None, start_max_rate: float = 0.0, **task_kwargs: Any
    ) -> None:
        super().__init__()
        self.task = AttitudeTask(**task_kwargs)
        if start_max_angle is not None:
            check_start_bounds(start_max_angle, start_max_rate)
        self.start_max_angle, self.start_max_rate = start_max_angle, start_max_rate
        self._batch = SpacecraftBatch(1, self.task)
        limit = self.task.max_torque
        self.action_space = gym.spaces.Box(-limit, limit, shape=(ACTION_DIM,), dtype=np.float64)
        high = np.array([1.0] * 4 + [np.inf] * 3)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"attitude", "angular_velocity"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: attitude, angular_velocity")
        for name, size in (("attitude", 4), ("angular_velocity", 3)):
            if name in options and np.shape(options[name]) != (size,):
                raise ValueError(f"{name} must have shape ({size},), got {np.shape(options[name])}")
        attitude, rate = options.get("attitude"), options.get("angular_velocity")
        if self.start_max_angle is not None and attitude is None and rate is None:
            q, omega, _ = random_starts(self.np_random, 1, self.start_max_angle, self.start_max_rate)
            attitude, rate = q[0], omega[0]
        obs = self._batch.reset(attitude, rate)[0]
        return obs, {"attitude_error": float(attitude_error(self._batch.q)[0])}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):  # the batch checks the rest (finiteness, reset state)
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        obs, cost, terminated, truncated, info = self._batch.step(action[None, :])
        info = {
            "cost": float(cost[0]),
            "penalty": float(info["penalty"][0]),
            "attitude_error": float(info["attitude_error"][0]),
            "applied_torque": info["applied_torque"][0],
        }
        return obs[0], -info["cost"], bool(terminated[0]), bool(truncated[0]), info
