"""The ADHDP update as one compiled (numba) pass per agent: explicit forward/backward, fused Adam.

Why compiled: the networks are tiny (64 hidden units), so the work of a step is a few thousand
multiply-adds per network. Run as dozens of separate torch ops, the step would cost a dispatch per op
and a dozen passes over the stacked parameters, optimiser state and gradients (several MB for 32
agents, so each pass goes out to L3; docs/benchmarks.md has the measurements). Here one call runs
the whole step for every agent, each agent's arrays staying in L1/L2 for its update: gradients are
formed in a small scratch buffer, clipped, and Adam and the Polyak update touch every weight once.

The math is :mod:`agents.reference` (autograd + ``torch.optim.Adam``) written out; tests hold the two
to a tight tolerance. The networks compute in float32 like the torch ones (states, torques and costs
come in as float64 and are rounded where torch would round them). ``fastmath`` allows only
reassociation and fused multiply-add, so that dot products vectorise; one compiled function gives
the same bits on every run. numba caches the compiled code beside this file (a machine's first run
compiles it; :func:`agents.stacked.compile_kernels` does it up front).

Flat parameter vectors are in torch ``parameters_to_vector`` order (see :mod:`agents.networks`):
``W1 (H, n_in), b1 (H), W2 (H, H), b2 (H), W3 (n_out, H), b3 (n_out)``, row-major.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dynamics import ACTION_DIM, STATE_DIM
from telemetry import fast_tanh

_FAST = {"reassoc", "contract"}
_JIT = dict(cache=True, fastmath=_FAST, boundscheck=False, error_model="numpy")

CRITIC_IN = STATE_DIM + ACTION_DIM
BETA1, BETA2, EPS = 0.9, 0.999, 1e-8  # torch.optim.Adam defaults

# Columns of the per-agent hyperparameter table ``hyper`` (K, N_HYPER), float64 (see ADHDPConfig).
(
    GAMMA,
    COST_SCALE,
    KAPPA,  # Huber κ; ∞ for ½e²
    TAU,  # Polyak rate; 1 for the basic variant (bootstrap from the online critic)
    ACTOR_L2,
    GRAD_CLIP,
    CRITIC_LR,
    ACTOR_LR,
    MAX_TORQUE,
    ACTOR_FREEZE,
    ACTOR_EVERY,
    ACTOR_SCALE,  # the actor's output scale f · u_max
    EFFORT,  # effort penalty ρ
    SATURATION,  # saturation barrier μ
    SATURATION_MARGIN,
    DECOUPLED_L2,  # 1: λ as AdamW's decoupled decay, 0: as a loss term
    FORGETTING,  # the quadratic critic's RLS forgetting factor λ_f
    STATE_SCALE,  # the quadratic learner's actor input scale, 7 columns from here
) = range(18)
N_HYPER = STATE_SCALE + STATE_DIM

#: The quadratic critic's inputs z = [sign(q0) q_{1:3}, ω, u / u_max] and its features: the products
#: z_i z_j (i ≤ j, row-major upper triangle), then 1.
QUADRATIC_IN = 9
QUADRATIC_FEATURES = QUADRATIC_IN * (QUADRATIC_IN + 1) // 2 + 1


_tanh = fast_tanh.tanh32  # within 6.5 ulp; branch-free, so a layer's activations vectorise


@njit(inline="always", **_JIT)
def _dense(p, w_off, b_off, n_in, n_out, x, out, activate):
    """out = W x + b (tanh'd when ``activate``), with W (n_out, n_in) and b stored in ``p``."""
    for o in range(n_out):
        acc = np.float32(0.0)
        row = w_off + o * n_in
        for i in range(n_in):
            acc += p[row + i] * x[i]
        out[o] = acc + p[b_off + o]
    if activate:
        for o in range(n_out):
            out[o] = _tanh(out[o])


@njit(inline="always", **_JIT)
def _offsets(n_in, hidden):
    """Where layers 2 and 3 (their weights) start in a flat MLP vector (``agents.networks.tensors``
    defines the layout; a test holds the two together)."""
    w2 = hidden * n_in + hidden
    return w2, w2 + hidden * hidden + hidden


@njit(inline="always", **_JIT)
def _mlp(p, n_in, hidden, n_out, x, h1, h2, y):
    """The 3-layer tanh MLP: activations h1, h2 and the last layer's pre-activation y. ``hidden`` 0:
    one linear layer, y = W x + b (the linear actor; h1, h2 unused)."""
    if hidden == 0:
        _dense(p, 0, n_out * n_in, n_in, n_out, x, y, False)
    else:
        w2, w3 = _offsets(n_in, hidden)
        _dense(p, 0, hidden * n_in, n_in, hidden, x, h1, True)
        _dense(p, w2, w2 + hidden * hidden, hidden, hidden, h1, h2, True)
        _dense(p, w3, w3 + n_out * hidden, hidden, n_out, h2, y, False)


@njit(inline="always", **_JIT)
def _back_dense(p, w_off, n_in, n_out, d_out, d_in):
    """d_in = Wᵀ d_out (row by row, so the inner loop runs over contiguous weights)."""
    for i in range(n_in):
        d_in[i] = 0.0
    for o in range(n_out):
        row = w_off + o * n_in
        d = d_out[o]
        for i in range(n_in):
            d_in[i] += p[row + i] * d


@njit(inline="always", **_JIT)
def _through_tanh(d, h, n):
    """d ← d · (1 − h²): back through h = tanh(·)."""
    for i in range(n):
        d[i] = d[i] - d[i] * h[i] * h[i]


@njit(inline="always", **_JIT)
def _outer_into(g, off, d_out, x, n_out, n_in):
    """g[W] = d_out ⊗ x for a weight (n_out, n_in) at ``off``, then its bias g[b] = d_out."""
    for o in range(n_out):
        row = off + o * n_in
        d = d_out[o]
        for i in range(n_in):
            g[row + i] = d * x[i]
    b = off + n_out * n_in
    for o in range(n_out):
        g[b + o] = d_out[o]


@njit(inline="always", **_JIT)
def _backward(p, n_in, hidden, n_out, h1, h2, d_y, d2, d1):
    """Back from d_y at the last layer's pre-activation to d2 and d1 at the hidden layers'."""
    w2, w3 = _offsets(n_in, hidden)
    _back_dense(p, w3, hidden, n_out, d_y, d2)
    _through_tanh(d2, h2, hidden)
    _back_dense(p, w2, hidden, hidden, d2, d1)
    _through_tanh(d1, h1, hidden)


@njit(inline="always", **_JIT)
def _mlp_grad(p, n_in, hidden, n_out, x, h1, h2, d_y, d2, d1, g):
    """Parameter gradient ``g`` (in the flat order of ``p``) of the MLP given d_y at its last
    pre-activation; d2, d1 are scratch and end as :func:`_backward` leaves them (``hidden`` 0: the
    linear layer's gradient d_y ⊗ x, d_y)."""
    if hidden == 0:
        _outer_into(g, 0, d_y, x, n_out, n_in)
    else:
        _backward(p, n_in, hidden, n_out, h1, h2, d_y, d2, d1)
        w2, w3 = _offsets(n_in, hidden)
        _outer_into(g, w3, d_y, h2, n_out, hidden)
        _outer_into(g, w2, d2, h1, hidden, hidden)
        _outer_into(g, 0, d1, x, hidden, n_in)


@njit(inline="always", **_JIT)
def _clip_coefficient(g, max_norm):
    """``clip_grad_norm_``'s factor: min(1, max_norm / (‖g‖ + 1e-6))."""
    sq = np.float32(0.0)
    for j in range(g.shape[0]):
        sq += g[j] * g[j]
    return min(1.0, max_norm / (math.sqrt(sq) + 1e-6))


@njit(inline="always", **_JIT)
def _adam(p, m, v, g, scale, step, lr):
    """One ``torch.optim.Adam`` step (defaults) on p with gradient ``scale · g``."""
    bias1 = 1.0 - BETA1**step
    bias2_sqrt = math.sqrt(1.0 - BETA2**step)
    step_size = np.float32(lr / bias1)
    inv_bias2_sqrt = np.float32(1.0 / bias2_sqrt)
    one_m_b1, b2, one_m_b2 = np.float32(1.0 - BETA1), np.float32(BETA2), np.float32(1.0 - BETA2)
    s = np.float32(scale)
    for j in range(p.shape[0]):
        gj = g[j] * s
        mj = m[j] + one_m_b1 * (gj - m[j])
        vj = v[j] * b2 + one_m_b2 * gj * gj
        m[j] = mj
        v[j] = vj
        p[j] -= step_size * mj / (math.sqrt(vj) * inv_bias2_sqrt + np.float32(EPS))


@njit(inline="always", **_JIT)
def _polyak(target, online, tau):
    """target ← lerp(target, online, τ), as ``torch.lerp`` computes it (exact copy at τ = 1)."""
    t = np.float32(tau)
    if tau < 0.5:
        for j in range(target.shape[0]):
            target[j] += t * (online[j] - target[j])
    else:
        r = np.float32(1.0) - t
        for j in range(target.shape[0]):
            target[j] = online[j] - (online[j] - target[j]) * r


@njit(inline="always", **_JIT)
def _actor_means(hidden, actor, scale, x, out):
    """π(x_k) for every agent: ``actor`` (K, P), ``scale`` (K,) its output scale (N·m), ``x`` (K, 7)
    float32 → ``out`` (K, 3) float32."""
    h1 = np.empty(hidden, np.float32)
    h2 = np.empty(hidden, np.float32)
    y = np.empty(ACTION_DIM, np.float32)
    for k in range(actor.shape[0]):
        u_max = np.float32(scale[k])
        _mlp(actor[k], STATE_DIM, hidden, ACTION_DIM, x[k], h1, h2, y)
        for a in range(ACTION_DIM):
            out[k, a] = _tanh(y[a]) * u_max


@njit(inline="always", **_JIT)
def _actor_descent(hidden, k, actor_state, hyper, xs, xs_next, d_r, scratch, mean_next_out):
    """Step 3 of every critic form, once its critic has given d_r = ∂J/∂r at r = π(x)/u_max: the
    penalties, back through scale·tanh and the actor, L2, clip, Adam; then π(x') with the updated
    actor into ``mean_next_out[k]``. ``scratch`` = (a1, a2, a_out, d_a, d2, d1, g_actor): a1, a2 and
    a_out (after tanh) hold the actor's forward pass at x; ``actor_state`` = (actor, actor_m, actor_v,
    actor_steps), the learner's arrays."""
    actor, actor_m, actor_v, actor_steps = actor_state
    a1, a2, a_out, d_a, d2, d1, g_actor = scratch
    n_actor = actor.shape[1]
    scale = np.float32(hyper[k, ACTOR_SCALE])
    inv_u_max = np.float32(1.0 / hyper[k, MAX_TORQUE])
    # dL/du: through u/u_max (critic input), plus the penalties on r = u/u_max: ½ρr² → ρr/u_max and
    # ½μ·max(0, |r| − m)² → μ·sign(r)·max(0, |r| − m)/u_max; then through scale·tanh to the last layer.
    effort, barrier = np.float32(hyper[k, EFFORT]), np.float32(hyper[k, SATURATION])
    margin = np.float32(hyper[k, SATURATION_MARGIN])
    for a in range(ACTION_DIM):
        r = (a_out[a] * scale) * inv_u_max
        d_u = d_r[a] + effort * r
        excess = abs(r) - margin
        if barrier != 0 and excess > 0:
            d_u += barrier * excess if r > 0 else -(barrier * excess)
        d = d_u * inv_u_max * scale
        d_a[a] = d - d * a_out[a] * a_out[a]
    _mlp_grad(actor[k], STATE_DIM, hidden, ACTION_DIM, xs, a1, a2, d_a, d2, d1, g_actor)
    l2 = np.float32(hyper[k, ACTOR_L2])
    if l2 != 0:
        if hyper[k, DECOUPLED_L2] != 0:  # AdamW: p ← p (1 − lr λ), before the Adam step
            shrink = np.float32(1.0 - hyper[k, ACTOR_LR] * hyper[k, ACTOR_L2])
            for i in range(n_actor):
                actor[k, i] *= shrink
        else:
            for i in range(n_actor):
                g_actor[i] += actor[k, i] * l2
    actor_steps[k] += 1
    coef = _clip_coefficient(g_actor, hyper[k, GRAD_CLIP])
    _adam(actor[k], actor_m[k], actor_v[k], g_actor, coef, actor_steps[k], hyper[k, ACTOR_LR])
    # The next action's mean, with the updated actor.
    _mlp(actor[k], STATE_DIM, hidden, ACTION_DIM, xs_next, a1, a2, a_out)
    for a in range(ACTION_DIM):
        mean_next_out[k, a] = _tanh(a_out[a]) * scale


@njit(inline="always", **_JIT)
def _adhdp_update(hidden, learner, step, transition, hyper, outputs):
    """One online ADHDP update at global step ``step`` of each agent k on its transition
    (x_k, u_k) → x'_k with cost c_k.

    ``learner`` = (actor, critic, target, actor_m, actor_v, critic_m, critic_v, actor_steps,
    critic_steps), per agent k, updated in place: (K, P) float32 flat weights and their Adam moments,
    (K,) int64 Adam step counts.
    ``transition`` = (x, u, x_next, cost, terminated, smoothing): x, x_next (K, 7), u (K, 3) the
    applied torque, cost (K,) and smoothing (K, 3) the TPS noise with σ applied (0 without TPS), all
    float64; terminated (K,) bool. ``hyper`` (K, N_HYPER) float64.
    ``outputs`` = (value, target, td, scaled_cost, updated, mean_next), written per agent: J(x, u)
    and y (critic before the update), y − J and c / α_cost (float64); did the actor step (bool);
    π(x') (float32) with the actor after the update.
    """
    actor, critic, target, actor_m, actor_v, critic_m, critic_v, actor_steps, critic_steps = learner
    x, u, x_next, cost, terminated, smoothing = transition
    value_out, target_out, td_out, scaled_cost_out, updated_out, mean_next_out = outputs
    n_actor, n_critic = actor.shape[1], critic.shape[1]
    a1 = np.empty(hidden, np.float32)
    a2 = np.empty(hidden, np.float32)
    a_out = np.empty(ACTION_DIM, np.float32)
    h1 = np.empty(hidden, np.float32)
    h2 = np.empty(hidden, np.float32)
    d1 = np.empty(hidden, np.float32)
    d2 = np.empty(hidden, np.float32)
    d_z = np.empty(CRITIC_IN, np.float32)
    d_a = np.empty(ACTION_DIM, np.float32)
    d_r = np.empty(ACTION_DIM, np.float32)
    j = np.empty(1, np.float32)
    d_j = np.empty(1, np.float32)
    z = np.empty(CRITIC_IN, np.float32)
    xs = np.empty(STATE_DIM, np.float32)
    xs_next = np.empty(STATE_DIM, np.float32)
    g_critic = np.empty(n_critic, np.float32)
    g_actor = np.empty(n_actor, np.float32)
    for k in range(actor.shape[0]):
        u_max = np.float32(hyper[k, MAX_TORQUE])
        inv_u_max = np.float32(1.0 / hyper[k, MAX_TORQUE])
        scale = np.float32(hyper[k, ACTOR_SCALE])
        for i in range(STATE_DIM):
            xs[i] = x[k, i]
            xs_next[i] = x_next[k, i]

        # 1. TD target y = c' + γ J̄(x', ũ'), ũ' = clip(π(x') + σ_tps ε, ±u_max) (γ = 0 at termination).
        _mlp(actor[k], STATE_DIM, hidden, ACTION_DIM, xs_next, a1, a2, a_out)
        for i in range(STATE_DIM):
            z[i] = xs_next[i]
        for a in range(ACTION_DIM):
            mean = _tanh(a_out[a]) * scale
            mean_next_out[k, a] = mean
            smoothed = min(max(mean + np.float32(smoothing[k, a]), -u_max), u_max)
            z[STATE_DIM + a] = smoothed * inv_u_max
        _mlp(target[k], CRITIC_IN, hidden, 1, z, h1, h2, j)
        scaled_cost = cost[k] / hyper[k, COST_SCALE]
        discount = np.float32(0.0) if terminated[k] else np.float32(hyper[k, GAMMA])
        y = np.float32(scaled_cost) + discount * j[0]

        # 2. Critic: value J(x, u); dL/dJ = clamp(J − y, ±κ) (κ = ∞ for ½e²); clip; Adam; Polyak.
        for i in range(STATE_DIM):
            z[i] = xs[i]
        for a in range(ACTION_DIM):
            z[STATE_DIM + a] = np.float32(u[k, a]) * inv_u_max
        _mlp(critic[k], CRITIC_IN, hidden, 1, z, h1, h2, j)
        value_out[k], target_out[k], td_out[k] = j[0], y, np.float64(y) - np.float64(j[0])
        scaled_cost_out[k] = scaled_cost
        kappa = hyper[k, KAPPA]
        d_j[0] = np.float32(min(max(j[0] - y, -kappa), kappa))
        _mlp_grad(critic[k], CRITIC_IN, hidden, 1, z, h1, h2, d_j, d2, d1, g_critic)
        critic_steps[k] += 1
        coef = _clip_coefficient(g_critic, hyper[k, GRAD_CLIP])
        _adam(critic[k], critic_m[k], critic_v[k], g_critic, coef, critic_steps[k], hyper[k, CRITIC_LR])
        _polyak(target[k], critic[k], hyper[k, TAU])

        updated_out[k] = step >= hyper[k, ACTOR_FREEZE] and step % hyper[k, ACTOR_EVERY] == 0
        if not updated_out[k]:
            continue
        # 3. Actor: gradient of J(x, π(x)) + ½ λ ‖w_a‖² (+ the effort and saturation penalties)
        # through the updated critic; clip; Adam.
        _mlp(actor[k], STATE_DIM, hidden, ACTION_DIM, xs, a1, a2, a_out)
        for a in range(ACTION_DIM):
            a_out[a] = _tanh(a_out[a])
            z[STATE_DIM + a] = (a_out[a] * scale) * inv_u_max
        _mlp(critic[k], CRITIC_IN, hidden, 1, z, h1, h2, j)
        # dJ/dz: back through the critic's layers to its input.
        d_j[0] = 1.0
        _backward(critic[k], CRITIC_IN, hidden, 1, h1, h2, d_j, d2, d1)
        _back_dense(critic[k], 0, CRITIC_IN, hidden, d1, d_z)
        for a in range(ACTION_DIM):
            d_r[a] = d_z[STATE_DIM + a]
        _actor_descent(hidden, k, (actor, actor_m, actor_v, actor_steps), hyper, xs, xs_next, d_r,
                       (a1, a2, a_out, d_a, d2, d1, g_actor), mean_next_out)  # fmt: skip


@njit(inline="always", **_JIT)
def _quadratic_inputs(x, u, inv_u_max, z):
    """z = [sign(q0) q_{1:3}, ω, u / u_max] (float64) into ``z``."""
    sign = 1.0 if x[0] >= 0 else -1.0  # q and −q are one attitude
    for i in range(3):
        z[i] = sign * x[1 + i]
        z[3 + i] = x[4 + i]
        z[6 + i] = u[i] * inv_u_max


@njit(inline="always", **_JIT)
def _quadratic_features(x, u, inv_u_max, z, phi):
    """z (:func:`_quadratic_inputs`) and its features φ(x, u) into ``phi``."""
    _quadratic_inputs(x, u, inv_u_max, z)
    n = 0
    for i in range(QUADRATIC_IN):
        for j in range(i, QUADRATIC_IN):
            phi[n] = z[i] * z[j]
            n += 1
    phi[n] = 1.0


@njit(inline="always", **_JIT)
def _quadratic_update(hidden, learner, step, transition, hyper, outputs):
    """One update of each agent k with the quadratic critic J(x, u) = w · φ(x, u) on its transition
    (x_k, u_k) → x'_k (:mod:`agents.quadratic`).

    ``learner`` = (actor, critic, covariance, actor_m, actor_v, actor_steps): the actor as ADHDP's
    (float32), w (K, F) and P (K, F, F) float64. ``transition``, ``hyper`` and ``outputs`` as
    :func:`_adhdp_update` (``smoothing`` unused).

    1. d = φ(x, u) − γ (1 − terminal) φ(x', π(x')); y = c' + γ (1 − terminal) w · φ(x', π(x'))
    2. recursive least-squares TD with forgetting λ_f (Bradtke & Barto 1996):
       g = P φ / (λ_f + dᵀ P φ); w ← w + g (c' − dᵀ w); P ← (P − g dᵀ P) / λ_f
    3. actor: ∂J/∂r at r = π(x)/u_max from the updated w, then :func:`_actor_descent`.
    """
    actor, critic, covariance, actor_m, actor_v, actor_steps = learner
    x, u, x_next, cost, terminated, _ = transition
    value_out, target_out, td_out, scaled_cost_out, updated_out, mean_next_out = outputs
    n_actor, f = actor.shape[1], critic.shape[1]
    a1 = np.empty(hidden, np.float32)
    a2 = np.empty(hidden, np.float32)
    a_out = np.empty(ACTION_DIM, np.float32)
    d1 = np.empty(hidden, np.float32)
    d2 = np.empty(hidden, np.float32)
    d_a = np.empty(ACTION_DIM, np.float32)
    d_r = np.empty(ACTION_DIM, np.float32)
    g_actor = np.empty(n_actor, np.float32)
    xs = np.empty(STATE_DIM, np.float32)
    xs_next = np.empty(STATE_DIM, np.float32)
    mean = np.empty(ACTION_DIM)
    z = np.empty(QUADRATIC_IN)
    phi = np.empty(f)
    phi_next = np.empty(f)
    d = np.empty(f)
    p_phi = np.empty(f)
    d_p = np.empty(f)
    for k in range(actor.shape[0]):
        inv_u_max = 1.0 / hyper[k, MAX_TORQUE]
        scale = np.float32(hyper[k, ACTOR_SCALE])
        w, p = critic[k], covariance[k]
        for i in range(STATE_DIM):  # the actor's inputs, scaled as torch scales float32 states
            xs[i] = np.float32(x[k, i]) * np.float32(hyper[k, STATE_SCALE + i])
            xs_next[i] = np.float32(x_next[k, i]) * np.float32(hyper[k, STATE_SCALE + i])

        # 1. Features of (x, u) and of (x', π(x')); J and y with the critic before the update.
        _mlp(actor[k], STATE_DIM, hidden, ACTION_DIM, xs_next, a1, a2, a_out)
        for a in range(ACTION_DIM):
            mean_next_out[k, a] = _tanh(a_out[a]) * scale
            mean[a] = mean_next_out[k, a]
        _quadratic_features(x_next[k], mean, inv_u_max, z, phi_next)
        _quadratic_features(x[k], u[k], inv_u_max, z, phi)
        scaled_cost = cost[k] / hyper[k, COST_SCALE]
        discount = 0.0 if terminated[k] else hyper[k, GAMMA]
        value, bootstrap = 0.0, 0.0
        for i in range(f):
            value += w[i] * phi[i]
            bootstrap += w[i] * phi_next[i]
            d[i] = phi[i] - discount * phi_next[i]
        y = scaled_cost + discount * bootstrap
        value_out[k], target_out[k], td_out[k], scaled_cost_out[k] = value, y, y - value, scaled_cost

        # 2. RLS-TD: P φ and dᵀ P, the gain, then w and P.
        forget = hyper[k, FORGETTING]
        denominator = forget
        for i in range(f):
            s = 0.0
            for j in range(f):
                s += p[i, j] * phi[j]
            p_phi[i] = s
            denominator += d[i] * s
        for j in range(f):
            d_p[j] = 0.0
        for i in range(f):
            di = d[i]
            for j in range(f):
                d_p[j] += di * p[i, j]
        error = y - value  # = c' − dᵀw
        inv_forget = 1.0 / forget
        for i in range(f):
            gain = p_phi[i] / denominator
            w[i] += gain * error
            for j in range(f):
                p[i, j] = (p[i, j] - gain * d_p[j]) * inv_forget

        updated_out[k] = step >= hyper[k, ACTOR_FREEZE] and step % hyper[k, ACTOR_EVERY] == 0
        if not updated_out[k]:
            continue
        # 3. Actor: ∂J/∂r_a = Σ_j (1 + [j = m]) w_{mj} z_j over the features that hold z_m, m = 6 + a.
        _mlp(actor[k], STATE_DIM, hidden, ACTION_DIM, xs, a1, a2, a_out)
        for a in range(ACTION_DIM):
            a_out[a] = _tanh(a_out[a])
            mean[a] = (a_out[a] * scale) * np.float32(inv_u_max)  # r, rounded as the critic's input
        _quadratic_inputs(x[k], mean, 1.0, z)
        for a in range(ACTION_DIM):
            m = 6 + a
            grad, n = 0.0, 0
            for i in range(QUADRATIC_IN):
                for j in range(i, QUADRATIC_IN):
                    if i == m:
                        grad += w[n] * z[j]
                    if j == m:
                        grad += w[n] * z[i]
                    n += 1
            d_r[a] = grad
        _actor_descent(hidden, k, (actor, actor_m, actor_v, actor_steps), hyper, xs, xs_next, d_r,
                       (a1, a2, a_out, d_a, d2, d1, g_actor), mean_next_out)  # fmt: skip


# Each kernel is compiled twice from the one body above: with the paper's hidden size as a constant
# (loops of known length unroll and vectorise: ~40 % faster) and for any hidden size.
PAPER_HIDDEN = 64


@njit(**_JIT)
def _actor_means_paper(hidden, actor, scale, x, out):  # hidden: PAPER_HIDDEN (as a constant here)
    _actor_means(PAPER_HIDDEN, actor, scale, x, out)


@njit(**_JIT)
def _actor_means_any(hidden, actor, scale, x, out):
    _actor_means(hidden, actor, scale, x, out)


def actor_means(hidden: int, actor, scale, x, out) -> None:
    """π(x_k) for every agent (see :func:`_actor_means`; ``scale`` (K,) float64), compiled for ``hidden``."""
    if hidden == PAPER_HIDDEN:
        _actor_means_paper(hidden, actor, scale, x, out)
    else:
        _actor_means_any(hidden, actor, scale, x, out)


@njit(**_JIT)
def _adhdp_update_paper(hidden, learner, step, transition, hyper, outputs):  # hidden: PAPER_HIDDEN
    _adhdp_update(PAPER_HIDDEN, learner, step, transition, hyper, outputs)


@njit(**_JIT)
def _adhdp_update_any(hidden, learner, step, transition, hyper, outputs):
    _adhdp_update(hidden, learner, step, transition, hyper, outputs)


def adhdp_update(hidden: int, learner: tuple, step: int, transition: tuple, hyper, outputs: tuple) -> None:
    """:func:`_adhdp_update` compiled for ``hidden``."""
    if hidden == PAPER_HIDDEN:
        _adhdp_update_paper(hidden, learner, step, transition, hyper, outputs)
    else:
        _adhdp_update_any(hidden, learner, step, transition, hyper, outputs)


@njit(**_JIT)
def tanh_into(x, out):
    """out = tanh(x) elementwise (float32 arrays) with the kernels' own tanh, for checking it."""
    for i in range(x.shape[0]):
        out[i] = _tanh(x[i])


@njit(**_JIT)
def _quadratic_update_paper(hidden, learner, step, transition, hyper, outputs):  # hidden: PAPER_HIDDEN
    _quadratic_update(PAPER_HIDDEN, learner, step, transition, hyper, outputs)


@njit(**_JIT)
def _quadratic_update_any(hidden, learner, step, transition, hyper, outputs):
    _quadratic_update(hidden, learner, step, transition, hyper, outputs)


def quadratic_update(hidden: int, learner: tuple, step: int, transition: tuple, hyper, outputs: tuple):
    """:func:`_quadratic_update` compiled for ``hidden``."""
    if hidden == PAPER_HIDDEN:
        _quadratic_update_paper(hidden, learner, step, transition, hyper, outputs)
    else:
        _quadratic_update_any(hidden, learner, step, transition, hyper, outputs)
