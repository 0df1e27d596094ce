"""The spacecraft compiled (numba): one RK4 step, one environment step, and many spacecraft stepped
in parallel, operation for operation as :func:`dynamics.rigid_body.rk4_step_single` and
:meth:`dynamics.SpacecraftBatch.step` on floats, so they give the same bits.

Compiled without fast-math so that nothing is fused or reordered; ``x ** 2`` and ``x ** 0.5`` are
``pow`` calls in CPython, so the exponents come in as data (a constant exponent would be compiled as
``x * x`` and ``sqrt``, which round differently); the cost, attitude error and rates are summed in
the order numpy's ``vecdot`` sums them. The training pass (``agents.block``) and the analyzers'
rollouts (``analysis.rollouts``) fly this one spacecraft.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["EXACT", "SIM_FIELDS", "fly_step", "rk4", "spacecraft_step", "task_constants"]

#: The spacecraft's constants as the pass takes them (``sim``, float64): dt, J and J⁻¹ (9 entries each,
#: row-major), the torque limit, the termination limits, the cost's weights and terminal penalty,
#: the saturation threshold (N·m), the exponents 2 and ½ (as data: see the module docstring), and
#: whether the quaternion's norm is CPython's ``pow`` (1) or ``sqrt`` (0).
DT, INERTIA, INERTIA_INV, MAX_TORQUE = 0, 1, 10, 19
ATTITUDE_LIMIT, RATE_LIMIT, K_ATT, K_RATE, K_TORQUE, PENALTY, SATURATED_AT, TWO, HALF = range(20, 29)
AS_PYTHON = HALF + 1
SIM_FIELDS = AS_PYTHON + 1

EXACT = dict(cache=True, boundscheck=False, error_model="numpy")  # no fast-math: Python's bits


def task_constants(task, saturation_threshold: float, *, as_python: bool = True) -> np.ndarray:
    """``sim`` for :class:`dynamics.AttitudeTask` ``task`` (J⁻¹ as the float path computes it);
    ``as_python=False``: the norm by ``sqrt``, which may differ from the float path in the last bit."""
    sim = np.zeros(SIM_FIELDS)
    inertia = np.array(task.inertia, dtype=np.float64)
    sim[DT] = task.dt
    sim[INERTIA : INERTIA + 9] = inertia.ravel()
    sim[INERTIA_INV : INERTIA_INV + 9] = np.linalg.inv(inertia).ravel()
    sim[MAX_TORQUE] = task.max_torque
    sim[ATTITUDE_LIMIT], sim[RATE_LIMIT] = task.attitude_limit, task.rate_limit
    sim[K_ATT], sim[K_RATE], sim[K_TORQUE] = task.k_att, task.k_rate, task.k_torque
    sim[PENALTY] = task.terminal_penalty
    sim[SATURATED_AT] = task.max_torque * saturation_threshold
    sim[TWO], sim[HALF] = 2.0, 0.5
    sim[AS_PYTHON] = float(as_python)
    return sim


@njit(**EXACT)
def rk4(x, m, sim, k, out):
    """One RK4 step of spacecraft ``x`` (7,) under torque ``m`` (3,), into ``out`` (7,):
    :func:`dynamics.rigid_body.rk4_step_single`, operation for operation (``k`` (4, 7) scratch)."""
    dt = sim[DT]
    j11, j12, j13 = sim[INERTIA], sim[INERTIA + 1], sim[INERTIA + 2]
    j21, j22, j23 = sim[INERTIA + 3], sim[INERTIA + 4], sim[INERTIA + 5]
    j31, j32, j33 = sim[INERTIA + 6], sim[INERTIA + 7], sim[INERTIA + 8]
    i11, i12, i13 = sim[INERTIA_INV], sim[INERTIA_INV + 1], sim[INERTIA_INV + 2]
    i21, i22, i23 = sim[INERTIA_INV + 3], sim[INERTIA_INV + 4], sim[INERTIA_INV + 5]
    i31, i32, i33 = sim[INERTIA_INV + 6], sim[INERTIA_INV + 7], sim[INERTIA_INV + 8]
    m1, m2, m3 = m[0], m[1], m[2]
    half = 0.5 * dt
    for stage in range(4):
        if stage == 0:
            q0, q1, q2, q3, w1, w2, w3 = x[0], x[1], x[2], x[3], x[4], x[5], x[6]
        else:
            h = dt if stage == 3 else half
            p = stage - 1
            q0, q1, q2, q3 = x[0] + h * k[p, 0], x[1] + h * k[p, 1], x[2] + h * k[p, 2], x[3] + h * k[p, 3]
            w1, w2, w3 = x[4] + h * k[p, 4], x[5] + h * k[p, 5], x[6] + h * k[p, 6]
        h1 = j11 * w1 + j12 * w2 + j13 * w3
        h2 = j21 * w1 + j22 * w2 + j23 * w3
        h3 = j31 * w1 + j32 * w2 + j33 * w3
        a1 = m1 - (w2 * h3 - w3 * h2)
        a2 = m2 - (w3 * h1 - w1 * h3)
        a3 = m3 - (w1 * h2 - w2 * h1)
        k[stage, 0] = -0.5 * (q1 * w1 + q2 * w2 + q3 * w3)
        k[stage, 1] = 0.5 * (q0 * w1 + q2 * w3 - q3 * w2)
        k[stage, 2] = 0.5 * (q0 * w2 + q3 * w1 - q1 * w3)
        k[stage, 3] = 0.5 * (q0 * w3 + q1 * w2 - q2 * w1)
        k[stage, 4] = i11 * a1 + i12 * a2 + i13 * a3
        k[stage, 5] = i21 * a1 + i22 * a2 + i23 * a3
        k[stage, 6] = i31 * a1 + i32 * a2 + i33 * a3
    sixth = dt / 6.0
    for i in range(7):
        out[i] = x[i] + sixth * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    two, root = sim[TWO], sim[HALF]  # pow, as CPython's ``**``
    if sim[AS_PYTHON] != 0.0:
        norm = (out[0] ** two + out[1] ** two + out[2] ** two + out[3] ** two) ** root
    else:  # a third faster where the bits need not be CPython's
        norm = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])
    for i in range(4):
        out[i] = out[i] / norm


@njit(**EXACT)
def spacecraft_step(x, torque, sim, steps, max_steps, scratch, x_next):
    """Step spacecraft ``x`` under the clipped ``torque`` (3,): its next state into ``x_next`` and
    (cost, attitude error, terminated, truncated), as :meth:`dynamics.SpacecraftBatch.step`."""
    rk4(x, torque, sim, scratch, x_next)
    vector_norm = math.sqrt(x_next[1] * x_next[1] + x_next[2] * x_next[2] + x_next[3] * x_next[3])
    error = 2.0 * math.atan2(vector_norm, abs(x_next[0]))
    rate_sq = x_next[4] * x_next[4] + x_next[5] * x_next[5] + x_next[6] * x_next[6]
    rate_limit = sim[RATE_LIMIT]
    terminated = error > sim[ATTITUDE_LIMIT] or rate_sq > rate_limit * rate_limit
    truncated = not terminated and steps >= max_steps
    effort = torque[0] * torque[0] + torque[1] * torque[1] + torque[2] * torque[2]
    cost = sim[K_ATT] * (1.0 - x_next[0] * x_next[0]) + sim[K_RATE] * rate_sq + sim[K_TORQUE] * effort
    cost = cost + (sim[PENALTY] if terminated else 0.0)
    return cost, error, terminated, truncated


@njit(parallel=True, cache=True, boundscheck=False, error_model="numpy")
def fly_step(x, torque, sim, steps, max_steps, alive, weight, gamma, outcome):
    """One step of every spacecraft row ``x`` (N, 7) still ``alive`` (N,) bool under ``torque``
    (N, 3) (clipped here to the limit), in parallel over rows, in place: ``steps`` (N,) counts each
    row's steps, ``weight`` (N,) its discount γ^t (multiplied by ``gamma`` after the step's cost is
    added), ``outcome`` (N, 3) accumulates the discounted cost, the steps and the torque components
    at the saturation threshold. A row stops (``alive`` False) on termination or truncation at
    ``max_steps``; returns how many rows are still alive."""
    n = x.shape[0]
    u_max = sim[MAX_TORQUE]
    chunks = (n + _ROWS - 1) // _ROWS
    still = np.zeros(chunks, np.int64)
    for c in prange(chunks):  # scratch per chunk of rows: per row, its allocations would dominate
        scratch, nxt, m = np.empty((4, 7)), np.empty(7), np.empty(3)
        for r in range(c * _ROWS, min(n, (c + 1) * _ROWS)):
            if not alive[r]:
                continue
            at_limit = 0
            for a in range(3):
                m[a] = min(max(torque[r, a], -u_max), u_max)
                at_limit += abs(m[a]) >= sim[SATURATED_AT]
            steps[r] += 1
            cost, _error, terminated, truncated = spacecraft_step(
                x[r], m, sim, steps[r], max_steps, scratch, nxt
            )
            outcome[r, 0] += weight[r] * cost
            outcome[r, 1] += 1.0
            outcome[r, 2] += at_limit
            weight[r] *= gamma
            for i in range(7):
                x[r, i] = nxt[i]
            if terminated or truncated:
                alive[r] = False
            else:
                still[c] += 1
    return still.sum()


#: Rows of :func:`fly_step` per parallel chunk.
_ROWS = 1024
