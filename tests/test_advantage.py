"""The advantage-replay learner: the batched lockstep learner against the plain autograd
reference, its exploration noise against the Ornstein–Uhlenbeck law, and its recorded critic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.advantage import StackedAdvantageReplay
from agents.config import VARIANTS, ADHDPConfig
from agents.networks import Actor, AdvantageCritic, num_params
from agents.reference import ReferenceAdvantageReplay
from agents.train import output_paths, train_agents
from analysis.recorded import network_of
from dynamics import ACTION_DIM, STATE_DIM, SpacecraftBatch
from telemetry import open_recording


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _small(**changes) -> ADHDPConfig:
    """``advantage-replay`` with a buffer that wraps and an actor that starts early and learns fast, so
    that a hundred steps exercise every branch."""
    return VARIANTS["advantage-replay"].replace(
        **{"replay_size": 60, "batch_size": 8, "actor_freeze_steps": 20, "actor_lr": 1e-4, **changes}
    )


def test_lockstep_learner_equals_the_autograd_reference():
    configs = [
        _small(exploration_correlation_time=0.3),  # Ornstein–Uhlenbeck noise
        _small(actor_freeze_steps=45, critic_lr=2e-3, actor_lr=3e-4),  # frozen while the others learn
        _small(target_network=True, exploration_correlation_time=0.0, state_scale=None),
        _small(grad_clip=0.1, gamma=0.97, cost_scale=30.0),  # the clip binds; other constants per row
    ]
    seeds = [4, 9, 2, 7]
    fast = StackedAdvantageReplay(configs, seeds)
    refs = [ReferenceAdvantageReplay(c, s) for c, s in zip(configs, seeds)]
    start = {i: fast.vectors(i) for i in range(4)}
    env = SpacecraftBatch(4, per_row=True)
    x = env.reset()
    updates = np.zeros(4, int)
    for step in range(120):  # the 60-transition buffers wrap twice
        u_fast, noise_fast = fast.act(x, step)
        for k, ref in enumerate(refs):
            u_ref, noise_ref = ref.act(x[k], step)
            np.testing.assert_allclose(noise_fast[k], noise_ref, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(u_fast[k], u_ref, atol=1e-4)  # float32 rounding, amplified by Adam
        x_next, cost, terminated, truncated, info = env.step(u_fast)
        flagged = terminated.copy()  # the craft never terminates here: flag some transitions so
        flagged[step % 4] |= step % 7 == 6  # that the buffers hold terminal ones (no bootstrap)
        out = fast.update(x, info["applied_torque"], cost, x_next, flagged, step)
        for k, ref in enumerate(refs):
            r = ref.step(x[k], info["applied_torque"][k], cost[k], x_next[k], flagged[k], step)
            assert out["actor_updated"][k] == r["actor_updated"]
            # y − J is a difference of two float32 values of ~1: absolute tolerance of their size
            np.testing.assert_allclose(out["td_error"][k], r["td_error"], rtol=1e-4, atol=2e-5)
            np.testing.assert_allclose(out["critic_value"][k], r["critic_value"], rtol=1e-4, atol=1e-6)
        updates += out["actor_updated"]
        done = terminated | truncated
        x = env.reset(mask=done) if done.any() else x_next
    assert updates.tolist() == [100, 75, 100, 100]
    for k, ref in enumerate(refs):
        ref_vectors, fast_vectors = ref.vectors(), fast.vectors(k)
        assert set(ref_vectors) == set(fast_vectors)
        for name, vec in ref_vectors.items():
            assert np.abs(vec - start[k][name]).max() > 1e-3, name  # training really moved them
            np.testing.assert_allclose(fast_vectors[name], vec, rtol=0, atol=3e-4)  # Adam amplifies rounding


def test_exploration_noise_follows_the_ornstein_uhlenbeck_law():
    # n_{t+1} = a n_t + σ √(1 − a²) ε: stationary σ, autocorrelation a^lag = exp(−lag·dt/θ⁻¹).
    config = VARIANTS["advantage-replay"].replace(
        exploration_correlation_time=0.3, exploration_sigma_start=0.15, exploration_sigma_end=0.15
    )
    sigma, theta_inv, dt = (
        config.exploration_sigma_start,
        config.exploration_correlation_time,
        config.control_period,
    )
    learner = StackedAdvantageReplay([config] * 16, list(range(16)))
    x = np.tile([1.0, 0, 0, 0, 0, 0, 0], (16, 1))
    noise = np.stack([learner.act(x, t)[1] for t in range(12_000)])[2000:]  # past the start at 0
    series = noise.transpose(1, 2, 0).reshape(-1, len(noise))  # (48, T)
    assert series.std() == pytest.approx(sigma, rel=0.04)
    centred = series - series.mean(axis=1, keepdims=True)
    for lag in (1, 30, 60):
        corr = (centred[:, lag:] * centred[:, :-lag]).mean() / centred.var()
        assert corr == pytest.approx(np.exp(-lag * dt / theta_inv), abs=0.04), lag
    # the actor's last layer starts at zero: the applied torque is the noise alone
    actions, drawn = StackedAdvantageReplay([config], [0]).act(x[:1], 0)
    np.testing.assert_array_equal(actions, np.clip(drawn, -config.max_torque, config.max_torque))


def test_the_recorded_critic_is_the_function_the_learner_trained(tmp_path):
    config = _small()
    (agent,) = output_paths(tmp_path, [config], [1])
    (summary,) = train_agents([agent], episodes=2, steps=150, weights_every=25, progress=False, rrd=False)
    assert summary.evaluation is not None
    with open_recording(agent.path) as rec:
        train = rec.scalars("train")
        steps, critics = rec.vectors("critic")
        _, actors = rec.vectors("actor")
        evaluation = rec.scalars("evaluation")
        program = network_of(rec, "critic")  # the analyzers' evaluator of the recorded program
    assert critics.shape[1] == num_params("value", config.hidden) + num_params("critic", config.hidden)
    module = AdvantageCritic(config.hidden, config.max_torque, config.control_period, config.state_scale)
    for checkpoint, weights in zip(steps[:-1], critics[:-1]):
        # critic_value at step s + 1 is J(x, u) with the weights after the update of step s
        row = int(np.flatnonzero(train["step"] == checkpoint + 1)[0])
        x, u = train["state"][row], train["action"][row]
        inputs = torch.as_tensor(np.concatenate([x, u])[None], dtype=torch.float32)
        analysed = float(program.forward(torch.from_numpy(weights)[None], inputs)[0, 0, 0])
        torch.nn.utils.vector_to_parameters(torch.from_numpy(weights), module.parameters())
        with torch.no_grad():
            plain = float(module(inputs[:, :STATE_DIM], inputs[:, STATE_DIM:]))
            zero_torque = float(module(inputs[:, :STATE_DIM], torch.zeros(1, ACTION_DIM)))
            value = float(module.value(inputs[:, :STATE_DIM] * module.state_scale))
        assert analysed == pytest.approx(train["critic_value"][row], rel=1e-5, abs=1e-6)
        assert plain == pytest.approx(analysed, rel=1e-6, abs=1e-7)
        assert zero_torque == pytest.approx(value, rel=1e-6, abs=1e-7)  # A(x, 0) = 0: J(x, 0) = V(x)
    # the greedy evaluation applies the final actor to the scaled state
    actor = Actor(config.hidden, config.actor_scale, config.state_scale)
    torch.nn.utils.vector_to_parameters(torch.from_numpy(actors[-1]), actor.parameters())
    with torch.no_grad():
        greedy = actor(torch.as_tensor(evaluation["state"], dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(evaluation["action"], np.clip(greedy, -0.5, 0.5), atol=2e-6)
    assert np.abs(greedy).max() > 1e-4  # the actor learned something, so the scale mattered


@pytest.mark.parametrize(
    "changes",
    [
        dict(tps=True),
        dict(actor_l2=0.1),
        dict(effort_penalty=1.0),
        dict(critic_loss="huber"),
        dict(batch_size=0),
        dict(state_scale=(1.0, 2.0)),
    ],
)
def test_options_the_advantage_learner_does_not_have_are_refused(changes):
    with pytest.raises(ValueError):
        VARIANTS["advantage-replay"].replace(**changes)


def test_the_advantage_options_are_refused_on_the_q_critic():
    for changes in (dict(state_scale=(1.0,) * 7), dict(exploration_correlation_time=0.3)):
        with pytest.raises(ValueError, match="critic_form 'advantage'"):
            VARIANTS["basic"].replace(**changes)


def test_action_gradient_is_the_critics_derivative_by_finite_differences():
    config = _small()
    learner = StackedAdvantageReplay([config, config], [0, 1])
    rng = np.random.default_rng(0)
    learner.state.critic[:] += rng.normal(0, 0.05, learner.state.critic.shape).astype(np.float32)
    x = np.array([[0.98, 0.15, -0.08, 0.03, 0.1, -0.2, 0.05], [0.9, -0.3, 0.2, 0.25, 0.0, 0.3, -0.1]])
    u = np.array([[0.1, -0.2, 0.3], [-0.4, 0.05, 0.0]])
    grad = learner.action_gradient(x, u)
    module = AdvantageCritic(
        config.hidden, config.max_torque, config.control_period, config.state_scale
    ).double()
    h = 1e-4
    for k in range(2):
        torch.nn.utils.vector_to_parameters(
            torch.from_numpy(learner.state.critic[k]).double(), module.parameters()
        )
        for a in range(3):
            step = np.eye(3)[a] * h
            with torch.no_grad():
                plus, minus = (
                    float(module(torch.from_numpy(x[k : k + 1]), torch.from_numpy((u[k] + s)[None])))
                    for s in (step, -step)
                )
            assert grad[k, a] == pytest.approx((plus - minus) / (2 * h), rel=1e-3, abs=1e-7)
    assert np.abs(grad).min() > 1e-5  # a real gradient, dt·∂Â/∂u


def test_a_mixed_run_trains_each_learner_and_records_each_critic(tmp_path):
    """ADHDP and advantage-replay agents in one call: each trains in its own lockstep, each greedy
    episode is its own final actor's, and the advantage target critic is recorded as the program."""
    configs = [VARIANTS["basic"], _small(target_network=True)]
    agents = output_paths(tmp_path, configs, [0])
    summaries = train_agents(agents, episodes=1, steps=120, weights_every=40, progress=False, rrd=False)
    for agent, summary, c in zip(agents, summaries, configs):
        with open_recording(agent.path) as rec:
            _, actors = rec.vectors("actor")
            evaluation = rec.scalars("evaluation")
            assert rec.config["lockstep_with"] == [agent.label]
            if c.advantage:
                _, targets = rec.vectors("target_critic")
                target = network_of(rec, "target_critic")
                x = torch.zeros(1, STATE_DIM + ACTION_DIM)
                x[0, 0] = 1.0
                assert target.forward(torch.from_numpy(targets[-1:]), x).shape == (1, 1, 1)
        assert summary.evaluation["steps"] == len(evaluation["step"])
        actor = Actor(c.hidden, c.actor_scale, c.state_scale)
        torch.nn.utils.vector_to_parameters(torch.from_numpy(actors[-1]), actor.parameters())
        with torch.no_grad():
            greedy = actor(torch.as_tensor(evaluation["state"], dtype=torch.float32)).double().numpy()
        np.testing.assert_allclose(evaluation["action"], np.clip(greedy, -0.5, 0.5), atol=2e-6)


def test_agents_of_different_sizes_are_refused_before_anything_is_written(tmp_path):
    agents = output_paths(tmp_path, [VARIANTS["basic"], _small(hidden=16)], [0])
    with pytest.raises(ValueError, match="share hidden size"):
        train_agents(agents, episodes=1, steps=10, progress=False, rrd=False)
    assert not list(tmp_path.iterdir())
