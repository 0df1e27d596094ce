"""The quadratic-critic learner (agents.quadratic): its kernel against the plain LSTD reference, its
critic against the analytic action-value of a linear-quadratic problem, and its recording."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg
import torch

from agents.config import VARIANTS, ADHDPConfig
from agents.networks import Actor, QuadraticCritic
from agents.quadratic import (
    StackedQuadraticLSTD,
    critic_program,
    program_cache,
    quadratic_inputs,
    quadratic_matrix,
)
from agents.reference import ReferenceQuadraticLSTD
from agents.train import learner_key, output_paths, train_agents
from analysis.programs import Program
from analysis.recorded import network_of
from dynamics import ACTION_DIM, STATE_DIM, AttitudeTask, SpacecraftBatch
from telemetry import open_recording


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _configs(actor_form: str) -> list[ADHDPConfig]:
    """Three agents that exercise every option of the learner: forgetting and prior, a frozen and a
    delayed actor, the effort and saturation penalties, L2 as a loss term and decoupled, a binding
    gradient clip, another γ and cost scale, an input scale; exploration large enough to end episodes."""
    base = ADHDPConfig(
        critic_form="quadratic",
        actor_form=actor_form,
        actor_lr=1e-3,
        actor_output_init=0.5,
        exploration_sigma_start=0.2,
        exploration_sigma_end=0.1,
        exploration_decay_steps=100,
    )
    return [
        base.replace(actor_l2=0.05, state_scale=(0.0, 5.0, 5.0, 5.0, 2.0, 2.0, 2.0)),
        base.replace(critic_forgetting=0.99, critic_prior=10.0, actor_freeze_steps=40, actor_every=3,
                     effort_penalty=0.5),
        base.replace(gamma=0.9, cost_scale=10.0, actor_l2=0.1, actor_l2_mode="decoupled",
                     saturation_penalty=2.0, saturation_margin=0.1, grad_clip=0.01),
    ]  # fmt: skip


@pytest.mark.parametrize("actor_form", ["mlp", "linear"])
def test_lockstep_learner_equals_the_plain_lstd_reference(actor_form):
    """The compiled recursion against the normal equations solved afresh each step (numpy) and the
    actor stepped by autograd and torch.optim, over episodes that terminate (the rate limit is
    lowered so that the exploration reaches it). Agents whose actor has a penalty or a decoupled L2
    differ from the reference by float32 rounding (~1e-7 in the actor), which reaches the critic
    through π(x'); without them the two agree to 1e-11."""
    configs, seeds = _configs(actor_form), [0, 1, 2]
    fast = StackedQuadraticLSTD(configs, seeds)
    refs = [ReferenceQuadraticLSTD(c, s) for c, s in zip(configs, seeds)]
    start = {name: refs[k].vectors()["actor"] for k, name in enumerate(seeds)}
    env = SpacecraftBatch(3, AttitudeTask(max_steps=60, rate_limit=0.03), per_row=True)
    x = env.reset()
    terminations = 0
    for step in range(200):
        actions, _ = fast.act(x, step)
        reference_actions = np.stack([r.act(x[k], step)[0] for k, r in enumerate(refs)])
        np.testing.assert_allclose(actions, reference_actions, atol=1e-6)
        x_next, cost, terminated, truncated, info = env.step(actions)
        out = fast.update(x, info["applied_torque"], cost, x_next, terminated, step)
        for k, r in enumerate(refs):
            o = r.step(x[k], info["applied_torque"][k], cost[k], x_next[k], bool(terminated[k]), step)
            for key in ("critic_value", "td_target", "td_error"):
                assert out[key][k] == pytest.approx(o[key], rel=1e-4, abs=3e-5), (step, k, key)
            assert out["actor_updated"][k] == o["actor_updated"]
        terminations += int(terminated.sum())
        done = terminated | truncated
        x = env.reset(mask=done) if done.any() else x_next
    assert terminations > 0  # the terminal branch (no bootstrap) was exercised
    for k, r in enumerate(refs):
        expected, got = r.vectors(), fast.vectors(k)
        np.testing.assert_allclose(got["actor"], expected["actor"], atol=3e-6)
        assert np.abs(expected["actor"] - start[seeds[k]]).max() > 1e-2  # each actor moved
        np.testing.assert_allclose(
            fast.state.critic[k], r.weights, rtol=1e-4, atol=1e-5 * np.abs(r.weights).max()
        )


def test_critic_converges_to_the_analytic_action_value_of_a_linear_quadratic_problem():
    """A linear plant s' = A s + B u with cost c = s'ᵀ Q s' + uᵀ R u and the zero policy has
    Q(s, u) = c(s, u) + γ V(A s + B u), V(s) = sᵀ P s, P = Aᵀ (Q + γ P) A (a Lyapunov equation). Fed
    such transitions (s in the state's q_{1:3}, ω slots, q0 = 1), the critic must reach that Q: the
    features, the TD recursion and the discount are all in it."""
    rng = np.random.default_rng(3)
    gamma, u_max = 0.9, 0.5
    a = np.eye(6) + 0.05 * rng.standard_normal((6, 6))
    a *= 0.95 / np.abs(np.linalg.eigvals(a)).max()
    b = 0.3 * rng.standard_normal((6, 3))
    q = np.diag([20.0, 20.0, 20.0, 2.0, 2.0, 2.0])
    r = 0.1 * np.eye(3)
    # P = γ Aᵀ P A + Aᵀ Q A
    p = scipy.linalg.solve_discrete_lyapunov(np.sqrt(gamma) * a.T, a.T @ q @ a)

    def analytic(s, u):
        s_next = a @ s + b @ u
        return s_next @ q @ s_next + u @ r @ u + gamma * s_next @ p @ s_next

    config = ADHDPConfig(
        critic_form="quadratic", gamma=gamma, critic_forgetting=1.0, critic_prior=1e8,
        actor_output_init=0.0, actor_freeze_steps=10**9,
    )  # fmt: skip
    learner = StackedQuadraticLSTD([config], [0])
    for _ in range(3000):
        s = rng.uniform(-0.3, 0.3, 6)
        u = rng.uniform(-u_max, u_max, 3)
        s_next = a @ s + b @ u
        cost = s_next @ q @ s_next + u @ r @ u
        learner.update(
            np.r_[1.0, s][None], u[None], np.array([cost]), np.r_[1.0, s_next][None], np.zeros(1, bool), 0
        )
    h = quadratic_matrix(learner.state.critic[0])
    for _ in range(20):
        s, u = rng.uniform(-0.3, 0.3, 6), rng.uniform(-u_max, u_max, 3)
        z = quadratic_inputs(np.r_[1.0, s], u, u_max)
        assert z @ h @ z + learner.state.critic[0, -1] == pytest.approx(analytic(s, u), rel=1e-6)
    # and its action gradient is that of the analytic Q
    s, u = rng.uniform(-0.3, 0.3, 6), rng.uniform(-u_max, u_max, 3)
    eps = 1e-5
    numeric = [(analytic(s, u + eps * e) - analytic(s, u - eps * e)) / (2 * eps) for e in np.eye(3)]
    np.testing.assert_allclose(learner.action_gradient(np.r_[1.0, s], u)[0], numeric, rtol=1e-5)


def test_q_and_minus_q_have_one_value():
    module = QuadraticCritic(0.5)
    with torch.no_grad():
        module.weight.copy_(torch.linspace(-1, 1, module.weight.numel()))
    x = torch.tensor([[0.9, 0.2, -0.3, 0.1, 0.4, -0.2, 0.05]])
    flipped = x.clone()
    flipped[:, :4] *= -1
    u = torch.tensor([[0.1, -0.2, 0.3]])
    with torch.no_grad():
        assert float(module(x, u)) == pytest.approx(float(module(flipped, u)), rel=1e-6)


@pytest.mark.parametrize("actor_form", ["mlp", "linear"])
def test_the_recorded_critic_and_actor_are_what_the_learner_trained(tmp_path, actor_form):
    """The recorded critic program, evaluated by the analyzers, equals the training's own J(x, u) at
    each checkpoint and the module; the greedy episode is the recorded final actor's torque."""
    config = _configs(actor_form)[0].replace(actor_freeze_steps=20)
    (agent,) = output_paths(tmp_path, [config], [1])
    (summary,) = train_agents([agent], episodes=2, steps=150, weights_every=25, progress=False, rrd=False)
    assert summary.evaluation is not None
    with open_recording(agent.path) as rec:
        train = rec.scalars("train")
        steps, critics = rec.vectors("critic")
        _, actors = rec.vectors("actor")
        evaluation = rec.scalars("evaluation")
        program = network_of(rec, "critic")
        assert rec.layouts["critic"]["form"].startswith("quadratic")
        assert rec.layouts["actor"]["mlp"]["sizes"][1:-1] == ([] if actor_form == "linear" else [64, 64])
    module = QuadraticCritic(config.max_torque)
    for checkpoint, weights in zip(steps[:-1], critics[:-1]):
        row = int(np.flatnonzero(train["step"] == checkpoint + 1)[0])
        x, u = train["state"][row], train["action"][row]
        inputs = torch.as_tensor(np.concatenate([x, u])[None], dtype=torch.float32)
        analysed = float(program.forward(torch.from_numpy(weights)[None], inputs)[0, 0, 0])
        torch.nn.utils.vector_to_parameters(torch.from_numpy(weights), module.parameters())
        with torch.no_grad():
            plain = float(module(inputs[:, :STATE_DIM], inputs[:, STATE_DIM:]))
        # float32 weights and inputs against the float64 fit
        assert analysed == pytest.approx(train["critic_value"][row], rel=1e-4, abs=1e-5)
        assert plain == pytest.approx(analysed, rel=1e-6, abs=1e-7)
    actor = Actor(config.actor_hidden, config.actor_scale, config.state_scale)
    torch.nn.utils.vector_to_parameters(torch.from_numpy(actors[-1]), actor.parameters())
    with torch.no_grad():
        greedy = actor(torch.as_tensor(evaluation["state"], dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(evaluation["action"], np.clip(greedy, -0.5, 0.5), atol=2e-6)
    assert np.abs(greedy).max() > 1e-4


def test_a_mixed_run_trains_each_learner_in_its_own_lockstep_as_each_trains_alone(tmp_path):
    """ADHDP agents, an MLP-actor and a linear-actor quadratic agent in one call: one lockstep per
    learner. With the simulator stepping each row as alone (``per_row``), each agent's recording
    equals its run alone, and each greedy episode is its own final actor's."""
    configs = [
        c.replace(name=f"a{i}")
        for i, c in enumerate(
            [VARIANTS["basic"], _configs("mlp")[0], _configs("linear")[1], VARIANTS["target"]]
        )
    ]
    options = dict(episodes=2, steps=80, weights_every=40, progress=False, rrd=False, per_row=True)
    together = output_paths(tmp_path / "together", configs, [0])
    summaries = train_agents(together, **options)
    for agent, summary, c in zip(together, summaries, configs):
        (alone,) = output_paths(tmp_path / "alone", [c], [0])
        train_agents([alone], **options)
        with open_recording(agent.path) as rec, open_recording(alone.path) as ref:
            group = [a.label for a, k in zip(together, configs) if learner_key(k) == learner_key(c)]
            assert rec.config["lockstep_with"] == group
            for stream in ("train", "episodes", "evaluation"):
                a, b = rec.scalars(stream), ref.scalars(stream)
                for field in set(a) - {"wall_time"}:
                    np.testing.assert_array_equal(
                        a[field], b[field], err_msg=f"{agent.label} {stream} {field}"
                    )
            for network in ("actor", "critic"):
                np.testing.assert_array_equal(rec.vectors(network)[1], ref.vectors(network)[1])
            _, actors = rec.vectors("actor")
            evaluation = rec.scalars("evaluation")
        actor = Actor(c.actor_hidden, c.actor_scale, c.state_scale)
        torch.nn.utils.vector_to_parameters(torch.from_numpy(actors[-1]), actor.parameters())
        with torch.no_grad():
            greedy = actor(torch.as_tensor(evaluation["state"], dtype=torch.float32)).double().numpy()
        np.testing.assert_allclose(evaluation["action"], np.clip(greedy, -0.5, 0.5), atol=2e-6)
        assert summary.evaluation["steps"] == len(evaluation["step"])


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(target_network=True), "target_network"),
        (dict(tps=True), "tps"),
        (dict(critic_loss="huber"), "critic_loss"),
        (dict(critic_forgetting=0.0), "critic_forgetting"),
        (dict(critic_forgetting=1.5), "critic_forgetting"),
        (dict(critic_prior=-1.0), "critic_prior"),
        (dict(actor_form="affine"), "actor_form"),
    ],
)
def test_options_the_quadratic_learner_does_not_have_are_refused(changes, message):
    with pytest.raises(ValueError, match=message):
        ADHDPConfig(critic_form="quadratic", **changes)


def test_the_linear_actor_needs_the_quadratic_critic():
    with pytest.raises(ValueError, match="linear"):
        ADHDPConfig(actor_form="linear")


def test_linear_actor_module_matches_its_layout():
    actor = Actor(0, 0.5)
    assert [name for name, _ in actor.named_parameters()] == ["out.weight", "out.bias"]
    x = torch.tensor([[1.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0]])
    assert actor(x).shape == (1, ACTION_DIM)


def test_the_critic_program_is_kept_between_runs_and_remade_when_damaged(tmp_path, monkeypatch):
    """The cached program is the export's own bytes; a damaged or unwritable cache costs an export."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    export = critic_program.__wrapped__  # past the in-process cache
    fresh = export(0.5)
    (kept,) = program_cache().iterdir()
    assert kept.read_bytes() == fresh and program_cache() == tmp_path / "cache" / "rl-landscape"
    program = Program.from_json(json.loads(fresh), source="critic")
    z = torch.randn(5, STATE_DIM), torch.randn(5, ACTION_DIM)
    critic = QuadraticCritic(0.5)
    flat = torch.nn.utils.parameters_to_vector(critic.parameters()).detach()[None]
    torch.testing.assert_close(program.forward(flat, *z)[0], critic(*z))
    with monkeypatch.context() as patched:  # read back, not exported again
        patched.setattr("telemetry.programs.export_program", lambda *a, **k: pytest.fail("exported"))
        assert export(0.5) == fresh
    kept.write_bytes(fresh[: len(fresh) // 2])  # torn
    assert export(0.5) == fresh and kept.read_bytes() == fresh
    assert export(0.25) != fresh and len(list(program_cache().iterdir())) == 2  # another torque limit
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "file"))
    (tmp_path / "file").write_text("not a folder")
    assert export(0.5) == fresh
