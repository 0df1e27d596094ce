"""ADHDP agents: the fast lockstep learner against the plain autograd reference, and training runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import kernels
from agents.config import VARIANTS
from agents.networks import Actor, Critic, layout, num_params, tensors
from agents.noise import NoiseStream
from agents.reference import ReferenceADHDP
from agents.stacked import StackedADHDP
from agents.train import output_paths, train_agents
from dynamics import ACTION_DIM, STATE_DIM, SpacecraftAttitudeEnv, SpacecraftBatch
from telemetry import open_recording


@pytest.fixture(autouse=True)
def _torch_settings():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as in training
    yield
    torch.set_flush_denormal(False)
    torch.set_num_threads(threads)


def _quick(config):
    """The variant with its actor schedule shortened so a few hundred steps exercise every branch (and
    an actor learning rate of at least 1e-4, so that its weights move measurably in them)."""
    return config.replace(
        actor_freeze_steps=min(config.actor_freeze_steps, 40),
        actor_every=min(config.actor_every, 3),
        actor_lr=max(config.actor_lr, 1e-4),
    )


def _modules(vectors, config):
    actor, critic, target = (
        Actor(config.hidden, config.max_torque),
        Critic(config.hidden, config.max_torque),
        None,
    )
    torch.nn.utils.vector_to_parameters(torch.from_numpy(vectors["actor"]), actor.parameters())
    torch.nn.utils.vector_to_parameters(torch.from_numpy(vectors["critic"]), critic.parameters())
    if "target_critic" in vectors:
        target = Critic(config.hidden, config.max_torque)
        torch.nn.utils.vector_to_parameters(torch.from_numpy(vectors["target_critic"]), target.parameters())
    return actor, critic, target


@pytest.mark.parametrize("variant", [v for v, c in VARIANTS.items() if c.critic_form == "q"])
def test_fast_update_equals_the_autograd_reference(variant):
    _assert_fast_equals_reference(_quick(VARIANTS[variant]))


@pytest.mark.slow
def test_fast_update_equals_the_autograd_reference_at_another_hidden_size():
    # Other sizes run a second compilation of the kernel (the paper's 64 is a compile-time constant).
    _assert_fast_equals_reference(_quick(VARIANTS["stabilized-tps"]).replace(hidden=24))


#: Issue #15's options of the actor's objective, each on a variant whose actor trains early.
ACTOR_OPTIONS = {
    "decoupled_l2": dict(actor_l2_mode="decoupled", actor_l2=0.5),
    "effort_penalty": dict(effort_penalty=2.0),
    "saturation_barrier": dict(saturation_penalty=5.0, saturation_margin=0.05),
    "output_fraction": dict(actor_output_fraction=0.3),
    "output_init": dict(actor_output_init=0.02),
    "all_at_once": dict(
        actor_l2_mode="decoupled",
        effort_penalty=1.0,
        saturation_penalty=3.0,
        saturation_margin=0.1,
        actor_output_fraction=0.6,
        gamma=0.99,
    ),
}


@pytest.mark.parametrize("option", list(ACTOR_OPTIONS))
def test_actor_objective_options_equal_the_autograd_reference(option):
    base = _quick(VARIANTS["stabilized"])
    config = base.replace(**ACTOR_OPTIONS[option])
    fast = _assert_fast_equals_reference(config)
    without = _assert_fast_equals_reference(base)
    # the option changed the learner beyond the tolerance of the comparison, so the test could fail
    assert np.abs(fast["actor"] - without["actor"]).max() > 1e-3


def test_actor_output_init_scales_only_the_last_layer_of_the_same_draws():
    from agents.networks import initial_parameters

    default = initial_parameters("actor", 64, torch.Generator().manual_seed(1))
    small = initial_parameters("actor", 64, torch.Generator().manual_seed(1), output_scale=0.02)
    last = 3 * 64 + 3  # W3 (3, 64) and b3 (3): the end of the flat vector
    torch.testing.assert_close(small[:-last], default[:-last], rtol=0, atol=0)
    torch.testing.assert_close(small[-last:], default[-last:] * 0.02, rtol=1e-6, atol=0)
    assert default[-last:].abs().max() > 0.05  # PyTorch's bound 1/√64 = 0.125


def test_actor_output_fraction_bounds_the_greedy_torque():
    config = VARIANTS["basic"].replace(actor_output_fraction=0.25)
    learner = StackedADHDP([config], [0])
    learner.state.actor[0, -3:] = 50.0  # output biases deep in saturation
    means = learner._means(np.tile([1.0, 0, 0, 0, 0.1, 0.1, 0.1], (1, 1)))
    np.testing.assert_allclose(np.abs(means), 0.25 * config.max_torque, rtol=1e-6)


def _assert_fast_equals_reference(config):
    ref, fast = ReferenceADHDP(config, seed=5), StackedADHDP([config], [5])
    env = SpacecraftAttitudeEnv()
    x, _ = env.reset()
    actor_updates = 0
    for step in range(300):
        u_ref, noise_ref = ref.act(x, step)
        u_fast, noise_fast = fast.act(x[None], step)
        np.testing.assert_array_equal(noise_fast[0], noise_ref)  # same random streams
        np.testing.assert_allclose(u_fast[0], u_ref, atol=1e-5)
        x_next, _, terminated, truncated, info = env.step(u_ref)
        r = ref.step(x, info["applied_torque"], info["cost"], x_next, terminated, step)
        f = fast.update(
            x[None],
            info["applied_torque"][None],
            np.array([info["cost"]]),
            x_next[None],
            np.array([terminated]),
            step,
        )
        assert f["actor_updated"][0] == r["actor_updated"]
        actor_updates += r["actor_updated"]
        np.testing.assert_allclose(f["td_error"][0], r["td_error"], rtol=1e-4, atol=1e-5)
        x = env.reset()[0] if terminated or truncated else x_next
    assert actor_updates >= 80
    ref_vectors, fast_vectors = ref.vectors(), fast.vectors(0)
    assert set(ref_vectors) == set(fast_vectors)
    for name in ref_vectors:
        moved = np.abs(ref_vectors[name] - StackedADHDP([config], [5]).vectors(0)[name]).max()
        assert moved > 1e-3, name  # training really changed the weights
        np.testing.assert_allclose(fast_vectors[name], ref_vectors[name], rtol=0, atol=1e-5)
    return fast_vectors


def test_compiled_tanh_is_within_8_ulp_of_the_exact_value():
    # Checked against float64 numpy, on a dense grid, near 0 (where tanh x ≈ x) and into saturation.
    x = np.concatenate(
        [np.linspace(-12, 12, 400_001), np.geomspace(1e-30, 1.0, 20_001), [0.0, 7.9, 7.91, 50.0, 1e30]]
    )
    x = np.concatenate([x, -x]).astype(np.float32)
    got = np.empty_like(x)
    kernels.tanh_into(x, got)
    exact = np.tanh(x.astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    assert np.all(np.abs(got - exact) <= 8 * ulp)  # measured: 6.5 ulp at most (with FMA)
    assert np.all(np.abs(got) <= 1.0) and np.array_equal(np.sign(got), np.sign(x))
    special = np.array([np.nan, np.inf, -np.inf], np.float32)
    kernels.tanh_into(special, out := np.empty_like(special))
    assert (
        np.isnan(out[0])
        and out[1] == pytest.approx(1.0, abs=3e-7)
        and out[2] == pytest.approx(-1.0, abs=3e-7)
    )


def test_lockstep_agents_equal_agents_trained_alone():
    configs = [_quick(VARIANTS["basic"]), _quick(VARIANTS["stabilized-tps"]), _quick(VARIANTS["target"])]
    seeds = [0, 1, 2]
    together = StackedADHDP(configs, seeds)
    alone = [StackedADHDP([c], [s]) for c, s in zip(configs, seeds)]
    env = SpacecraftBatch(3)
    x = env.reset()
    for step in range(200):
        u, _ = together.act(x, step)
        for i, agent in enumerate(alone):
            u_i, _ = agent.act(x[i : i + 1], step)
            np.testing.assert_allclose(u_i[0], u[i], atol=1e-5)
        x_next, cost, terminated, truncated, info = env.step(u)
        together.update(x, info["applied_torque"], cost, x_next, terminated, step)
        for i, agent in enumerate(alone):
            agent.update(
                x[i : i + 1],
                info["applied_torque"][i : i + 1],
                cost[i : i + 1],
                x_next[i : i + 1],
                terminated[i : i + 1],
                step,
            )
        done = terminated | truncated
        x = env.reset(mask=done) if done.any() else x_next
    for i, agent in enumerate(alone):
        for name, vec in agent.vectors(0).items():
            np.testing.assert_allclose(together.vectors(i)[name], vec, atol=1e-5)
    # Dropping an agent from the lockstep keeps the others' state.
    kept = together.select([0, 2])
    np.testing.assert_array_equal(kept.vectors(1)["actor"], together.vectors(2)["actor"])
    assert kept.state.actor_steps.tolist() == [together.state.actor_steps[0], together.state.actor_steps[2]]


@pytest.mark.parametrize("hidden", [64, 5])
def test_the_kernels_flat_layout_is_the_recorded_layout_and_torchs_order(hidden):
    for kind, n_in, module in (
        ("actor", STATE_DIM, Actor(hidden, 0.5)),
        ("critic", STATE_DIM + ACTION_DIM, Critic(hidden, 0.5)),
    ):
        by_name = {t["name"]: t for t in tensors(kind, hidden)}
        # torch's own parameter order and shapes, against the layout's
        offset = 0
        for name, param in module.named_parameters():
            assert by_name[name]["offset"] == offset and by_name[name]["shape"] == list(param.shape)
            offset += param.numel()
        assert offset == num_params(kind, hidden) == layout(kind, hidden, 0.5)["dim"]
        # the compiled kernel's offsets of layers 2 and 3
        w2, w3 = kernels._offsets.py_func(n_in, hidden)
        assert (w2, w3) == (by_name["fc2.weight"]["offset"], by_name["out.weight"]["offset"])


def _one_update(config, x, u, cost, x_next, terminated, step=0, seed=3):
    learner = StackedADHDP([config], [seed])
    learner.act(x[None], step)
    before = learner.vectors(0)
    out = learner.update(x[None], u[None], np.array([cost]), x_next[None], np.array([terminated]), step)
    return learner, before, out


X = np.array([0.9, 0.3, -0.2, 0.25, 0.1, -0.2, 0.3])
X = np.concatenate([X[:4] / np.linalg.norm(X[:4]), X[4:]])
X_NEXT = X + np.array([0.0, 0.001, 0.0, -0.001, 0.01, 0.0, -0.01])
U = np.array([0.2, -0.4, 0.1])


def test_td_target_bootstraps_from_the_target_critic_and_not_at_termination():
    config = VARIANTS["stabilized"]  # cost scaling 10, target critic, no TPS
    _, before, out = _one_update(config, X, U, 12.5, X_NEXT, terminated=False)
    actor, _, target = _modules(before, config)
    with torch.no_grad():
        x_next = torch.tensor(X_NEXT, dtype=torch.float32)[None]
        expected = 12.5 / 10.0 + 0.95 * float(target(x_next, actor(x_next))[0])
    assert out["td_target"][0] == pytest.approx(expected, rel=1e-6)
    assert out["scaled_cost"][0] == pytest.approx(1.25)
    _, _, out = _one_update(config, X, U, 312.5, X_NEXT, terminated=True)
    assert out["td_target"][0] == pytest.approx(31.25, rel=1e-7)  # c' + penalty' (in the cost), no bootstrap
    _, critic_before, _ = _modules(before, config)
    with torch.no_grad():
        value = float(
            critic_before(
                torch.tensor(X, dtype=torch.float32)[None], torch.tensor(U, dtype=torch.float32)[None]
            )[0]
        )
    assert out["critic_value"][0] == pytest.approx(value, rel=1e-6)
    assert out["td_error"][0] == pytest.approx(31.25 - value, rel=1e-6)


def test_polyak_update_of_the_target_critic_and_basic_bootstraps_from_itself():
    config = VARIANTS["target"]
    learner, before, _ = _one_update(config, X, U, 3.0, X_NEXT, terminated=False)
    after = learner.vectors(0)
    expected = (1 - config.tau) * before["target_critic"] + config.tau * after["critic"]
    np.testing.assert_allclose(after["target_critic"], expected, rtol=1e-6, atol=1e-8)
    assert np.abs(after["target_critic"] - after["critic"]).max() > 1e-4
    # basic: no target network; its bootstrap is the online critic before the update (τ = 1).
    basic = VARIANTS["basic"]
    learner, before, out = _one_update(basic, X, U, 3.0, X_NEXT, terminated=False)
    np.testing.assert_array_equal(learner.state.target[0], learner.state.critic[0])
    actor, critic, _ = _modules(before, basic)
    with torch.no_grad():
        x_next = torch.tensor(X_NEXT, dtype=torch.float32)[None]
        expected_target = 3.0 + 0.95 * float(critic(x_next, actor(x_next))[0])
    assert out["td_target"][0] == pytest.approx(expected_target, rel=1e-6)


def test_target_policy_smoothing_noise_is_clipped_to_the_actuator_bounds():
    config = VARIANTS["stabilized-tps"].replace(tps_sigma_fraction=3.0)  # so that clipping happens
    _learner, before, out = _one_update(config, X, U, 1.0, X_NEXT, terminated=False, seed=9)
    actor, _, target = _modules(before, config)
    eps = NoiseStream(9).next("tps")  # the agent's own TPS stream, drawn independently here
    with torch.no_grad():
        x_next = torch.tensor(X_NEXT, dtype=torch.float32)[None]
        mean = actor(x_next)[0].numpy()
        smoothed = np.clip(mean + 3.0 * 0.5 * eps, -0.5, 0.5)
        assert np.any(np.abs(mean + 1.5 * eps) > 0.5)  # the clip is active in this case
        expected = 0.1 + 0.95 * float(target(x_next, torch.tensor(smoothed, dtype=torch.float32)[None])[0])
    assert out["td_target"][0] == pytest.approx(expected, rel=1e-6)


def test_cost_scaling_leaves_the_greedy_action_unchanged_on_a_fixed_critic():
    torch.manual_seed(0)
    critic = Critic(64, 0.5)
    scaled = Critic(64, 0.5)
    scaled.load_state_dict(critic.state_dict())
    with torch.no_grad():  # J' = J / α_cost: scale the output layer
        scaled.out.weight /= 10.0
        scaled.out.bias /= 10.0
    grid = torch.linspace(-0.5, 0.5, 21)
    actions = torch.cartesian_prod(grid, grid, grid)
    x = torch.tensor(X, dtype=torch.float32).expand(len(actions), 7)
    with torch.no_grad():
        j, j_scaled = critic(x, actions), scaled(x, actions)
    assert int(j.argmin()) == int(j_scaled.argmin())
    torch.testing.assert_close(j_scaled, j / 10.0, rtol=1e-5, atol=1e-7)
    # and the actor's gradient direction through the critic is unchanged
    u = torch.zeros(1, 3, requires_grad=True)
    (g,) = torch.autograd.grad(critic(x[:1], u).sum(), u)
    u2 = torch.zeros(1, 3, requires_grad=True)
    (g2,) = torch.autograd.grad(scaled(x[:1], u2).sum(), u2)
    torch.testing.assert_close(g2 * 10.0, g, rtol=1e-5, atol=1e-7)


def _train(tmp_path, name, variants, seeds, episodes=2, steps=300, **kw):
    agents = output_paths(tmp_path / name, [VARIANTS[v] for v in variants], seeds)
    return agents, train_agents(
        agents, episodes=episodes, steps=steps, weights_every=100, progress=False, **kw
    )


def test_training_is_deterministic(tmp_path):
    a, _ = _train(tmp_path, "a", ["stabilized-tps"], [4], rrd=False)
    b, _ = _train(tmp_path, "b", ["stabilized-tps"], [4], rrd=False)
    with open_recording(a[0].path) as ra, open_recording(b[0].path) as rb:
        sa, sb = ra.scalars("train"), rb.scalars("train")
        for field in sa:
            if field != "wall_time":
                np.testing.assert_array_equal(
                    sa[field].view(np.uint8), sb[field].view(np.uint8), err_msg=field
                )
        for name in ra.vector_streams:
            np.testing.assert_array_equal(
                ra.vectors(name)[1].view(np.uint32), rb.vectors(name)[1].view(np.uint32)
            )
        assert ra.config == rb.config and ra.run_id != rb.run_id


def test_a_recorded_run_reads_back_with_every_stream(tmp_path):
    agents, summaries = _train(tmp_path, "run", ["target", "basic"], [0, 1], episodes=3, steps=250)
    assert len(summaries) == 4
    for agent, summary in zip(agents, summaries):
        with open_recording(agent.path) as rec:
            train = rec.scalars("train")
            episodes = rec.scalars("episodes")
            n = len(train["step"])
            assert n == summary.steps == int(episodes["steps"].sum())
            np.testing.assert_array_equal(train["step"], np.arange(n))
            assert len(episodes["step"]) == 3 and summary.episodes == 3
            # episode index and sim_time restart with every episode
            ends = np.cumsum(episodes["steps"])
            np.testing.assert_array_equal(train["episode"], np.searchsorted(ends, np.arange(n), side="right"))
            assert train["sim_time"][0] == 0.0 and np.all(train["sim_time"] < 250 * 0.01)
            assert np.all(np.abs(train["action"]) <= 0.5)
            np.testing.assert_allclose(
                train["td_error"], train["td_target"] - train["critic_value"], atol=1e-6
            )
            expected_names = {"actor", "critic"} | (
                {"target_critic"} if agent.config.target_network else set()
            )
            assert set(rec.vector_streams) == expected_names
            steps, matrix = rec.vectors("actor")
            expected = sorted({s for s in range(n) if s % 100 == 0} | set((ends - 1).tolist()))
            assert steps.tolist() == expected
            assert np.isfinite(matrix).all()
            assert rec.layouts["actor"]["mlp"]["sizes"] == [7, 64, 64, 3]
            assert rec.metadata["variant"] == agent.config.name
            assert rec.config["agent"] == agent.config.to_dict()
        assert agent.path.with_suffix(".rrd").exists()
    # Agents dropping out of the lockstep (K = 4, 3, ...) reuse the one compiled specialisation: a
    # second one would cost a user ~35 s of compiling in the middle of training.
    assert len(kernels._adhdp_update_paper.signatures) == 1
    assert len(kernels._actor_means_paper.signatures) == 1  # acting and the greedy evaluation share it


def test_divergence_ends_that_run_cleanly_and_the_others_go_on(tmp_path):
    broken = VARIANTS["basic"].replace(name="broken", critic_lr=1e30)
    agents = output_paths(tmp_path / "div", [broken, VARIANTS["basic"]], [0])
    # Trained separately: one run alone diverges and ends cleanly (in lockstep: the next test).
    summaries = train_agents(agents[:1], episodes=2, steps=200, weights_every=50, progress=False, rrd=False)
    healthy = train_agents(agents[1:], episodes=2, steps=200, weights_every=50, progress=False, rrd=False)
    assert summaries[0].diverged and "non-finite" in summaries[0].diverged
    assert healthy[0].diverged is None and healthy[0].episodes == 2
    with open_recording(agents[0].path) as rec:
        events = rec.events()
        assert [e["kind"] for e in events] == ["diverged"]
        assert len(rec.scalars("train")["step"]) == events[0]["step"] + 1


def test_divergence_in_lockstep_drops_only_that_agent(tmp_path, monkeypatch):
    from agents import stacked

    real_finite = stacked.StackedADHDP.finite

    def finite_but_agent_1_breaks(self):
        ok = real_finite(self)
        if self.k == 2 and self._calls >= 3:
            ok[1] = False
        self._calls += 1
        return ok

    monkeypatch.setattr(stacked.StackedADHDP, "_calls", 0, raising=False)
    monkeypatch.setattr(stacked.StackedADHDP, "finite", finite_but_agent_1_breaks)
    agents, summaries = _train(tmp_path, "lock", ["basic"], [0, 1], episodes=2, steps=200, rrd=False)
    assert summaries[0].diverged is None and summaries[0].episodes == 2
    assert summaries[1].diverged is not None
    with open_recording(agents[1].path) as rec:
        assert rec.events()[0]["kind"] == "diverged"
    with open_recording(agents[0].path) as rec:
        assert len(rec.scalars("episodes")["step"]) == 2


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--variant", "nope"], "unknown variant"),
        (["--episodes", "-1"], "positive integer"),
        (["--steps", "0"], "positive integer"),
        (["--seed", "-2"], "non-negative"),
        (["--seeds", "3-1"], "bad seed list"),
        (["--weights-every", "0"], "positive integer"),
    ],
)
def test_bad_train_arguments_exit_2_with_one_line(args, text, tmp_path, cli):
    out = cli("train", "--out", str(tmp_path / "x"), "--no-progress", *args)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert text in out.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


def test_train_refuses_to_overwrite_without_force(tmp_path, cli):
    out = cli(
        "train",
        "--variant",
        "basic",
        "--episodes",
        "1",
        "--steps",
        "50",
        "--out",
        str(tmp_path),
        "--no-progress",
    )
    assert out.returncode == 0, out.stderr
    assert "basic-seed0" in out.stdout and "final err" in out.stdout
    mcap = tmp_path / "basic-seed0.mcap"
    before = mcap.read_bytes()
    again = cli(
        "train",
        "--variant",
        "basic",
        "--episodes",
        "1",
        "--steps",
        "50",
        "--out",
        str(tmp_path),
        "--no-progress",
    )
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    assert mcap.read_bytes() == before
    forced = cli(
        "train",
        "--variant",
        "basic",
        "--episodes",
        "1",
        "--steps",
        "50",
        "--out",
        str(tmp_path),
        "--no-progress",
        "--force",
    )
    assert forced.returncode == 0


def test_the_greedy_evaluation_episode_is_noise_free_and_does_not_learn(tmp_path):
    config = VARIANTS["target"].replace(actor_freeze_steps=0, actor_every=1, actor_output_fraction=0.8)
    agents = output_paths(tmp_path / "ev", [config, VARIANTS["basic"]], [3])
    summaries = train_agents(agents, episodes=2, steps=200, weights_every=50, progress=False, rrd=False)
    for agent, summary in zip(agents, summaries):
        c = agent.config
        with open_recording(agent.path) as rec:
            train, ev = rec.scalars("train"), rec.scalars("evaluation")
            _, actors = rec.vectors("actor")
        n = len(ev["step"])
        assert n == summary.evaluation["steps"] and 0 < n <= 200
        np.testing.assert_array_equal(ev["step"], train["step"][-1] + 1 + np.arange(n))
        assert (ev["episode"] == 2).all() and ev["sim_time"][0] == 0.0
        # every torque is the final actor's own, clipped: no noise, and the weights never change
        actor = Actor(c.hidden, c.actor_scale)
        torch.nn.utils.vector_to_parameters(torch.from_numpy(actors[-1]), actor.parameters())
        with torch.no_grad():
            greedy = actor(torch.as_tensor(ev["state"], dtype=torch.float32)).double().numpy()
        np.testing.assert_allclose(ev["action"], np.clip(greedy, -c.max_torque, c.max_torque), atol=2e-6)
        # a real episode of the simulator from the paper's start, driven by those torques
        env = SpacecraftAttitudeEnv()
        x, _ = env.reset()
        for t in range(n):
            np.testing.assert_allclose(ev["state"][t], x, atol=1e-9)
            x, _, terminated, _, info = env.step(ev["action"][t])
            assert ev["cost"][t] == pytest.approx(info["cost"], rel=1e-12)
            assert ev["attitude_error"][t] == pytest.approx(info["attitude_error"], rel=1e-12)
            assert ev["angular_rate"][t] == pytest.approx(np.linalg.norm(x[4:]), rel=1e-12)
            assert ev["terminal"][t] == terminated
        assert ev["terminal"][-1] or n == 200
        # the summary's final error is in degrees: that of the simulator's last state
        assert summary.evaluation["final_attitude_error_deg"] == pytest.approx(
            np.degrees(info["attitude_error"]), rel=1e-12
        )


def test_without_evaluation_no_evaluation_stream_is_recorded(tmp_path):
    agents = output_paths(tmp_path / "noev", [VARIANTS["basic"]], [0])
    (summary,) = train_agents(agents, episodes=1, steps=50, progress=False, rrd=True, evaluate=False)
    assert summary.evaluation is None
    with open_recording(agents[0].path) as rec:
        assert "evaluation" not in rec.step_streams


def test_random_training_starts_are_each_episode_s_own_and_the_paper_s_stay(tmp_path):
    from agents.train import AgentSpec, training_starts
    from dynamics import attitude_error, default_start

    config = VARIANTS["remedy-random"]
    agents = [
        AgentSpec(config, 4, tmp_path / "r.mcap"),
        AgentSpec(VARIANTS["remedy"], 4, tmp_path / "p.mcap"),
    ]
    train_agents(agents, episodes=3, steps=40, progress=False, rrd=False, evaluate=False)
    q, omega = training_starts(config, 4, 3)
    assert training_starts(VARIANTS["remedy"], 4, 3) is None
    for path, expected in ((agents[0].path, np.concatenate([q, omega], 1)), (agents[1].path, None)):
        with open_recording(path) as rec:
            train = rec.scalars("train", ("episode", "state"))
        firsts = np.stack([train["state"][np.flatnonzero(train["episode"] == e)[0]] for e in range(3)])
        if expected is None:  # the paper's start, every episode
            expected = np.tile(np.concatenate(default_start()), (3, 1))
        np.testing.assert_allclose(firsts, expected, rtol=1e-14, atol=1e-16)  # (q normalised: last bit)
    angles = np.rad2deg(attitude_error(q))
    assert len(set(angles.round(6))) == 3 and (angles <= config.start_max_angle_deg).all()
    assert (np.linalg.norm(omega, axis=1) <= config.start_max_rate).all()
    again = training_starts(config, 4, 3)
    np.testing.assert_array_equal(again[0], q)  # from the agent's seed: the same run, the same starts
    assert not np.array_equal(training_starts(config, 5, 3)[0], q)
