"""A discrete linear system with a quadratic cost, as a Gymnasium environment: the case whose every
value is known in closed form (the cost of a linear policy is a discrete Lyapunov equation's
solution), against which the true-cost surfaces of :mod:`analysis.truth` are validated."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

#: The default plant: a lightly damped oscillator, sampled (x = [position, velocity], u = force).
DEFAULT_A = [[1.0, 0.1], [-0.1, 0.98]]
DEFAULT_B = [[0.0], [0.1]]


class LinearQuadraticEnv(gym.Env):
    """x_{t+1} = A x_t + B u_t with the cost c_t = x_tᵀ Q x_t + u_tᵀ R u_t.

    ## Action space
    ``Box(-inf, inf, (m,), float64)``: u, applied as given (no limit).

    ## Observation space
    ``Box(-inf, inf, (n,), float64)``: the state x.

    ## Reward
    ``−c_t``, the cost of the state the action is taken in and of the action.

    ## Starting state
    x_0 ~ N(0, ``start_scale``² I) from ``self.np_random``.

    ## Episode end
    No termination; truncation after ``max_steps`` steps.

    ## Arguments
    ``A`` (n × n), ``B`` (n × m), ``Q`` (n × n, default I), ``R`` (m × m, default I), ``start_scale=1.0``,
    ``max_steps=200``. Registered as ``LinearQuadratic-v0``.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (Gymnasium's convention)

    def __init__(
        self,
        A: Any = DEFAULT_A,
        B: Any = DEFAULT_B,
        Q: Any = None,
        R: Any = None,
        start_scale: float = 1.0,
        max_steps: int = 200,
    ) -> None:
        super().__init__()
        self.A, self.B = np.array(A, dtype=np.float64), np.array(B, dtype=np.float64)
        n, m = self.B.shape
        if self.A.shape != (n, n):
            raise ValueError(f"A must be {n}x{n} for a B of shape {self.B.shape}, got {self.A.shape}")
        self.Q = np.eye(n) if Q is None else np.array(Q, dtype=np.float64)
        self.R = np.eye(m) if R is None else np.array(R, dtype=np.float64)
        if self.Q.shape != (n, n) or self.R.shape != (m, m):
            raise ValueError(f"Q must be {n}x{n} and R {m}x{m}")
        self.start_scale, self.max_steps = float(start_scale), int(max_steps)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, shape=(m,), dtype=np.float64)
        self.x = np.zeros(n)
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x = self.start_scale * self.np_random.standard_normal(len(self.x))
        self.t = 0
        return self.x.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        u = np.asarray(action, dtype=np.float64).reshape(self.B.shape[1])
        cost = float(self.x @ self.Q @ self.x + u @ self.R @ u)
        self.x = self.A @ self.x + self.B @ u
        self.t += 1
        return self.x.copy(), -cost, False, self.t >= self.max_steps, {"cost": cost}
