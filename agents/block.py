"""The training step of a lockstep of agents as one compiled (numba) pass over a block of steps: act
(the actor's mean plus exploration noise, clipped), step every spacecraft (RK4), learn (the
learner's own update kernel), and write the step's record into the recorder group's buffers.

The pass performs the operations of the Python path in the same order, so it gives the same bits:
the spacecraft is :mod:`dynamics.compiled` (see there), acting is
:meth:`agents.stacked.StackedADHDP.act`, the update the learner's kernel itself.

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
from dynamics.compiled import DT, EXACT, MAX_TORQUE, SATURATED_AT, SIM_FIELDS, task_constants
from dynamics.compiled import spacecraft_step as _spacecraft

__all__ = ["SIM_FIELDS", "adhdp_block", "quadratic_block", "task_constants"]


@njit(**EXACT)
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


@njit(**EXACT)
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


@njit(inline="always", **EXACT)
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


@njit(**EXACT)
def _adhdp_block_paper(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._adhdp_update_paper, kernels._actor_means_paper, learner, hyper, act,
                  sim, env, noise, stats, columns, last, step0, n_max)  # fmt: skip


@njit(**EXACT)
def _adhdp_block_any(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._adhdp_update_any, kernels._actor_means_any, learner, hyper, act, sim,
                  env, noise, stats, columns, last, step0, n_max)  # fmt: skip


@njit(**EXACT)
def _quadratic_block_paper(hidden, learner, hyper, act, sim, env, noise, stats, columns, last, step0, n_max):
    return _block(hidden, kernels._quadratic_update_paper, kernels._actor_means_paper, learner, hyper, act,
                  sim, env, noise, stats, columns, last, step0, n_max)  # fmt: skip


@njit(**EXACT)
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
