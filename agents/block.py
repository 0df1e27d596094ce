"""The training step of a lockstep of agents as one compiled (numba) pass over a block of steps: act
(the actor's mean plus exploration noise, clipped), step every spacecraft (RK4), learn (the
learner's own update kernel), and write the step's record into the recorder group's buffers.

The pass performs the operations of the Python path in the same order, so it gives the same bits:

* the spacecraft is :func:`dynamics.rigid_body.rk4_step_single` on floats (how one spacecraft, or a
  ``per_row`` batch, is stepped), compiled without fast-math so that nothing is fused or reordered;
  ``x ** 2`` and ``x ** 0.5`` are ``pow`` calls there, as in CPython, so the exponents come in as
  data (a constant exponent would be compiled as ``x * x`` and ``sqrt``, which round differently);
  the cost, the attitude error and the rates are :class:`dynamics.SpacecraftBatch`'s (numpy's
  ``vecdot`` sums in order);
* acting is :meth:`agents.stacked.StackedADHDP.act`, the update the learner's kernel itself.

A block ends after the first step that needs a decision of the Python loop (an episode end, a
non-finite TD error or action), or after ``n_max`` steps (the loop sets it to end at the next
checkpoint, finite check, refill of the noise buffers or of the recorder's buffers). The loop then
finishes that last step as it finishes every step (checkpoints, episode ends, dropping agents).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agents import kernels
from dynamics import ACTION_DIM, STATE_DIM

__all__ = ["SIM_FIELDS", "adhdp_block", "quadratic_block", "task_constants"]

#: The spacecraft's constants as the pass takes them (``sim``, float64): dt, J and J⁻¹ (9 entries each,
#: row-major), the torque limit, the termination limits, the cost's weights and terminal penalty,
#: the saturation threshold (N·m), and the exponents 2 and ½ (as data: see the module docstring).
DT, INERTIA, INERTIA_INV, MAX_TORQUE = 0, 1, 10, 19
ATTITUDE_LIMIT, RATE_LIMIT, K_ATT, K_RATE, K_TORQUE, PENALTY, SATURATED_AT, TWO, HALF = range(20, 29)
SIM_FIELDS = HALF + 1

_EXACT = dict(cache=True, boundscheck=False, error_model="numpy")  # no fast-math: Python's bits


def task_constants(task, saturation_threshold: float) -> np.ndarray:
    """``sim`` for :class:`dynamics.AttitudeTask` ``task`` (J⁻¹ as the float path computes it)."""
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
    return sim


@njit(**_EXACT)
def _rk4(x, m, sim, k, out):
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
    norm = (out[0] ** two + out[1] ** two + out[2] ** two + out[3] ** two) ** root
    for i in range(4):
        out[i] = out[i] / norm


@njit(**_EXACT)
def _spacecraft(x, torque, sim, steps, max_steps, scratch, x_next):
    """Step spacecraft ``x`` under the clipped ``torque`` (3,): its next state into ``x_next`` and
    (cost, attitude error, terminated, truncated), as :meth:`dynamics.SpacecraftBatch.step`."""
    _rk4(x, torque, sim, scratch, x_next)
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


@njit(**_EXACT)
def _act(mean, explore, step, sigma_start, sigma_span, inv_decay, sim, noise_out, torque_out):
    """The applied torque of one agent: clip(mean + σ z, ±u_max), σ at global step ``step`` of the
    exploration schedule, as :meth:`StackedADHDP.act`, then the simulator's own clip; a non-finite
    action becomes 0 (the loop's guard). Returns whether it was finite."""
    no_decay = 1.0 if inv_decay == np.inf else 0.0  # σ_end from step 0
    frac = min(1.0, step * inv_decay) if step else no_decay
    sigma = sigma_start + frac * sigma_span
    u_max = sim[MAX_TORQUE]
    sane = True
    for a in range(ACTION_DIM):
        noise_out[a] = sigma * explore[a]
        action = np.float64(mean[a]) + noise_out[a]
        action = max(min(action, u_max), -u_max)
        torque_out[a] = action
        sane = sane and math.isfinite(action)
    for a in range(ACTION_DIM):
        torque_out[a] = min(max(torque_out[a], -u_max), u_max) if sane else 0.0
    return sane


@njit(**_EXACT)
def _add_stats(stats, k, cost, torque, td, saturated_at):
    """Agent ``k``'s step into its episode statistics, as :meth:`agents.train.EpisodeStats.add`."""
    steps, total_cost, saturated, td_sum, td_sq, td_abs = stats
    at_limit = 0
    for a in range(ACTION_DIM):
        at_limit += abs(torque[a]) >= saturated_at
    steps[k] += 1
    total_cost[k] += cost
    saturated[k] += at_limit
    td_sum[k] += td
    td_sq[k] += td * td
    td_abs[k] += abs(td)


@njit(inline="always", **_EXACT)
def _block(hidden, update, means, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    """Up to ``n_max`` lockstep steps from global step ``step0``; returns how many ran (see the
    module docstring for where it stops).

    ``act`` = (mean (K, 3) float32, have_mean, input_scale (K, 7) float32, scaled, sigma_start,
    sigma_span, inv_decay (K,)): the actor's mean at ``env``'s states if ``have_mean`` (else computed
    here), with updated means left in ``mean``. ``env`` = (x (K, 7), env_steps (K,) int64,
    max_steps): the states, left at the last step's next states. ``noise`` = (explore (K, B, 3),
    explore_pos, tps (K, B, 3), tps_pos, tps_sigma (K,), use_tps). ``stats``: the episode statistics
    (steps, total_cost, saturated, td_sum, td_sq, td_abs), added to. ``columns``: the recorder
    group's buffers (state, action, noise, cost, scaled_cost, td_error, td_target, critic_value,
    attitude_error, terminal, actor_updated, sim_time) and the row to start at. ``last`` =
    (terminated, truncated, sane) (K,) bool of the last step."""
    mean, have_mean, input_scale, scaled, sigma_start, sigma_span, inv_decay = act
    x, env_steps, max_steps = env
    explore, explore_pos, tps, tps_pos, tps_sigma, use_tps = noise
    st_steps = stats[0]
    (c_state, c_action, c_noise, c_cost, c_scaled, c_td, c_target, c_value, c_error, c_terminal,
     c_updated, c_sim_time, row0) = columns  # fmt: skip
    last_terminated, last_truncated, last_sane = last
    k_agents = x.shape[0]
    x_next = np.empty_like(x)
    torque = np.empty((k_agents, ACTION_DIM))
    cost = np.empty(k_agents)
    terminated = np.empty(k_agents, np.bool_)
    smoothing = np.zeros((k_agents, ACTION_DIM))
    scratch = np.empty((4, STATE_DIM))
    inputs = np.empty((k_agents, STATE_DIM), np.float32)
    value, target, td = np.empty(k_agents), np.empty(k_agents), np.empty(k_agents)
    scaled_cost, updated = np.empty(k_agents), np.empty(k_agents, np.bool_)
    mean_next = np.empty((k_agents, ACTION_DIM), np.float32)
    dt, saturated_at = sim[DT], sim[SATURATED_AT]
    actor_scale = np.ascontiguousarray(hyper[:, kernels.ACTOR_SCALE])
    n = 0
    while n < n_max:
        step = step0 + n
        row = row0 + n
        if not have_mean:
            for k in range(k_agents):
                for i in range(STATE_DIM):
                    inputs[k, i] = np.float32(x[k, i]) * input_scale[k, i] if scaled else np.float32(x[k, i])
            means(hidden, learner[0], actor_scale, inputs, mean)
        stop = False
        for k in range(k_agents):
            sane = _act(mean[k], explore[k, explore_pos + n], step, sigma_start[k], sigma_span[k],
                        inv_decay[k], sim, c_noise[row, k], torque[k])  # fmt: skip
            env_steps[k] += 1
            cost[k], error, terminated[k], truncated = _spacecraft(
                x[k], torque[k], sim, env_steps[k], max_steps, scratch, x_next[k]
            )
            if use_tps:
                for a in range(ACTION_DIM):
                    smoothing[k, a] = tps_sigma[k] * tps[k, tps_pos + n, a]
            for i in range(STATE_DIM):
                c_state[row, k, i] = x[k, i]
            for a in range(ACTION_DIM):
                c_action[row, k, a] = torque[k, a]
            c_cost[row, k], c_error[row, k], c_terminal[row, k] = cost[k], error, terminated[k]
            c_sim_time[row, k] = st_steps[k] * dt
            last_terminated[k], last_truncated[k], last_sane[k] = terminated[k], truncated, sane
            stop = stop or terminated[k] or truncated or not sane
        update(hidden, learner, step, (x, torque, x_next, cost, terminated, smoothing), hyper,
               (value, target, td, scaled_cost, updated, mean_next))  # fmt: skip
        for k in range(k_agents):
            c_scaled[row, k], c_td[row, k], c_target[row, k] = scaled_cost[k], td[k], target[k]
            c_value[row, k], c_updated[row, k] = value[k], updated[k]
            _add_stats(stats, k, cost[k], torque[k], td[k], saturated_at)
            stop = stop or not math.isfinite(td[k])
            for i in range(STATE_DIM):
                x[k, i] = x_next[k, i]
            for a in range(ACTION_DIM):
                mean[k, a] = mean_next[k, a]
        have_mean = True
        n += 1
        if stop:
            break
    return n


@njit(**_EXACT)
def _adhdp_block_paper(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._adhdp_update_paper, kernels._actor_means_paper, learner, hyper, act,
                  sim, env, noise, stats, columns, last, step0, n_max)  # fmt: skip


@njit(**_EXACT)
def _adhdp_block_any(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._adhdp_update_any, kernels._actor_means_any, learner, hyper, act, sim,
                  env, noise, stats, columns, last, step0, n_max)  # fmt: skip


@njit(**_EXACT)
def _quadratic_block_paper(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._quadratic_update_paper, kernels._actor_means_paper, learner, hyper, act,
                  sim, env, noise, stats, columns, last, step0, n_max)  # fmt: skip


@njit(**_EXACT)
def _quadratic_block_any(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._quadratic_update_any, kernels._actor_means_any, learner, hyper, act,
                  sim, env, noise, stats, columns, last, step0, n_max)  # fmt: skip


def adhdp_block(hidden: int, *args) -> int:
    """:func:`_block` with ADHDP's update, compiled for ``hidden``."""
    if hidden == kernels.PAPER_HIDDEN:
        return _adhdp_block_paper(hidden, *args)
    return _adhdp_block_any(hidden, *args)


def quadratic_block(hidden: int, *args) -> int:
    """:func:`_block` with the quadratic critic's update, compiled for ``hidden`` (0: the linear actor)."""
    if hidden == kernels.PAPER_HIDDEN:
        return _quadratic_block_paper(hidden, *args)
    return _quadratic_block_any(hidden, *args)
