"""Stable-Baselines3 through ``agents.sb3.LandscapeCallback``: TD3 and SAC on Pendulum-v1, recorded
while they learn, then analysed by ``landscape analyze`` unchanged."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

sb3 = pytest.importorskip("stable_baselines3")

import landscape.cli  # noqa: E402
from agents.sb3 import LandscapeCallback  # noqa: E402
from telemetry import open_recording  # noqa: E402

RERUN = [sys.executable, "-m", "rerun"]
#: Slow tier: Stable-Baselines3 learns for a while in each fixture.
pytestmark = pytest.mark.slow
STEPS, LEARNING_STARTS = 1500, 500


@pytest.fixture(scope="module", params=["TD3", "SAC"])
def learned(request, tmp_path_factory):
    algo = getattr(sb3, request.param)
    path = tmp_path_factory.mktemp("sb3") / f"{request.param}.mcap"
    model = algo(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=LEARNING_STARTS,
        policy_kwargs={"net_arch": [64, 64]},
        seed=0,
        device="cpu",
    )
    model.learn(STEPS, callback=LandscapeCallback(path, weights_every=250))
    return request.param, model, path


def _load(module: torch.nn.Module, flat: np.ndarray) -> torch.nn.Module:
    torch.nn.utils.vector_to_parameters(torch.as_tensor(flat), module.parameters())
    return module


def test_the_callback_records_every_transition_and_the_models_weights(learned):
    import copy

    name, model, path = learned
    with open_recording(path) as rec:
        train = rec.scalars("train")
        steps, critics = rec.vectors("critic")
        _, target_critics = rec.vectors("target_critic")
        target_actors = rec.vectors("target_actor")[1] if name == "TD3" else None
        assert rec.config["objective"] == "reward" and rec.config["user"]["algorithm"] == name
        # the environment, for --truth: Pendulum's torque is SB3's [-1, 1] action times 2
        assert rec.config["env"] == {
            "id": "Pendulum-v1",
            "kwargs": {},
            "action_scale": [2.0],
            "action_bias": [0.0],
        }
    assert len(train["step"]) == STEPS and np.all(np.abs(train["action"]) <= 1.0)  # SB3's scaled actions
    np.testing.assert_array_equal(train["step"], np.arange(STEPS))
    assert np.isfinite(train["td_target"]).all() and np.isfinite(train["critic_value"]).all()
    # checkpoints: the first transition, every 250, and every episode end (Pendulum: 200 steps)
    expected = {0} | set(range(0, STEPS, 250)) | set(range(199, STEPS, 200))
    assert steps.tolist() == sorted(expected)
    # at each checkpoint, the recorded critic value is the model's first Q-head with the weights
    # recorded at that step (the weights when the transition was recorded, before SB3's update)
    critic, target_critic = copy.deepcopy(model.policy.critic), copy.deepcopy(model.policy.critic_target)
    target_actor = copy.deepcopy(model.policy.actor_target) if target_actors is not None else None
    gamma = model.gamma
    for k in (1, len(steps) // 2, len(steps) - 1):
        s = int(steps[k])
        x = torch.as_tensor(train["state"][s : s + 1], dtype=torch.float32)
        a = torch.as_tensor(train["action"][s : s + 1], dtype=torch.float32)
        with torch.no_grad():
            q1 = _load(critic, critics[k])(x, a)[0].item()
        assert train["critic_value"][s] == pytest.approx(q1, rel=1e-5, abs=1e-5), s
        if target_actor is not None:  # TD3: y = r + γ (1 − terminated) min_k Q̄_k(s', π̄(s'))
            x2 = torch.as_tensor(train["next_state"][s : s + 1], dtype=torch.float32)
            with torch.no_grad():
                a2 = _load(target_actor, target_actors[k])(x2)
                q_next = min(q.item() for q in _load(target_critic, target_critics[k])(x2, a2))
            y = train["reward"][s] + gamma * (1 - float(train["terminal"][s])) * q_next
            assert train["td_target"][s] == pytest.approx(y, rel=1e-5, abs=1e-4), s


def test_landscape_analyze_works_on_an_sb3_recording(learned):
    _, _, path = learned
    out = path.with_suffix(".analysis.rrd")
    done = subprocess.run(
        [sys.executable, "-m", "landscape.cli", "analyze", str(path), "--resolution", "9", "--samples", "256",
         "--probes", "64"],
        capture_output=True,
        text=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    arrays = np.load(out.with_suffix(".npz"))
    assert arrays["critic_values"].shape == (9, 9) and np.isfinite(arrays["critic_values"]).all()
    assert arrays["actor_values"].shape == (9, 9) and np.isfinite(arrays["actor_values"]).all()
    verify = subprocess.run([*RERUN, "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


def _analyze(capsys, *argv: str) -> subprocess.CompletedProcess:
    """``landscape analyze ARGV`` in this process (the CLI's own exit status and stderr; one test
    above runs it as a process of its own)."""
    capsys.readouterr()
    code = landscape.cli.main(["analyze", *argv, "--no-progress"])
    return subprocess.CompletedProcess(argv, code, "", capsys.readouterr().err)


def test_the_second_q_head_on_request_and_a_missing_one_refused(learned, tmp_path, capsys):
    _, _, path = learned

    def analyze(out, *extra):
        return _analyze(
            capsys,
            str(path),
            "-o",
            str(out),
            "--resolution",
            "9",
            "--samples",
            "256",
            "--probes",
            "64",
            *extra,
        )

    for out, extra in (("q1.rrd", ()), ("q2.rrd", ("--critic-output", "1"))):
        done = analyze(tmp_path / out, *extra)
        assert done.returncode == 0, done.stderr
    q2, q1 = np.load(tmp_path / "q2.npz"), np.load(tmp_path / "q1.npz")
    assert q2["critic_values"].shape == q1["critic_values"].shape
    assert not np.allclose(q2["critic_values"], q1["critic_values"])  # another head, another surface
    assert "output 1" in (tmp_path / "q2.md").read_text()
    bad = analyze(tmp_path / "bad.rrd", "--critic-output", "2")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "output" in bad.stderr.strip().splitlines()[-1] and not (tmp_path / "bad.rrd").exists()
    if learned[0] == "TD3":  # a deterministic actor has no entropy term
        bad = analyze(tmp_path / "bad.rrd", "--entropy")
        assert bad.returncode == 2 and "Traceback" not in bad.stderr and not (tmp_path / "bad.rrd").exists()
        assert "no policy distribution" in bad.stderr.strip().splitlines()[-1]


def test_sac_entropy_surface_equals_sacs_own_actor_loss_by_hand(learned):
    """--entropy: every grid point equals SAC's actor loss mean α log π(ã|x) − Q1(x, ã) computed
    with SB3's own actor and critic classes (the grid point's weights loaded into a copy), torch's
    Normal log-density and the tanh correction, at the same noise draw."""
    import copy

    from analysis import GridOptions, actor_landscape
    from analysis.errors import AnalysisError

    name, model, path = learned
    grid = GridOptions(resolution=(5, 3), seed=3)
    with open_recording(path) as rec:
        if name != "SAC":
            with pytest.raises(AnalysisError, match="no policy distribution"):
                actor_landscape(rec, grid, probes=32, entropy=True)
            return
        land = actor_landscape(rec, grid, probes=32, entropy=True)
        plain = actor_landscape(rec, grid, probes=32)
        train = rec.scalars("train")
        critic_final = rec.vectors("critic")[1][-1]
        assert rec.config["user"]["policy_distribution"] == "squashed_gaussian"
    alpha = float(train["entropy_coef"][-1])
    assert land.info["entropy_coef"] == alpha and 0 < alpha < 1
    assert np.all(np.diff(train["entropy_coef"][LEARNING_STARTS + 1 :]) != 0)  # α learns as SAC runs
    states = torch.as_tensor(train["state"][land.sample_steps], dtype=torch.float32)
    eps = torch.as_tensor(np.random.default_rng(3).standard_normal((len(states), 1)), dtype=torch.float32)
    actor, critic = copy.deepcopy(model.policy.actor), _load(copy.deepcopy(model.policy.critic), critic_final)
    for i, j in ((0, 0), (2, 1), (4, 2), (1, 2)):
        w = land.plane.points(np.array([land.alphas[i]]), np.array([land.betas[j]]))[0]
        _load(actor, w.astype(np.float32))
        with torch.no_grad():
            mean, log_std, _ = actor.get_action_dist_params(states)
            u = mean + log_std.exp() * eps
            log_pi = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(1)
            log_pi -= torch.log(1 - torch.tanh(u) ** 2 + 1e-6).sum(1)
            q1 = critic(states, torch.tanh(u))[0][:, 0]
            expected = float((alpha * log_pi - q1).mean())
        assert land.values[i, j] == pytest.approx(expected, rel=1e-4, abs=1e-4), (i, j)
    assert not np.allclose(land.values, plain.values)  # the entropy term and the noise change the surface


def test_sac_with_gsde_records_its_mean_action_and_no_distribution(tmp_path, capsys):
    """gSDE's noise is not a function of the state alone: the callback records the mean action only,
    says so in the config, and --entropy is refused in one line."""
    path = tmp_path / "gsde.mcap"
    model = sb3.SAC("MlpPolicy", "Pendulum-v1", use_sde=True, learning_starts=100, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [16, 16]})  # fmt: skip
    model.learn(400, callback=LandscapeCallback(path, weights_every=100, rrd=False))
    with open_recording(path) as rec:
        assert rec.config["user"]["policy_distribution"] == "none (gSDE)"
        assert "entropy_coef" not in rec.scalars("train") and "distribution" not in rec.layouts["actor"]
    base = [str(path), "--resolution", "5", "--samples", "64", "--probes", "16"]
    done = _analyze(capsys, *base, "-o", str(tmp_path / "ok.rrd"))
    assert done.returncode == 0, done.stderr
    bad = _analyze(capsys, *base, "-o", str(tmp_path / "bad.rrd"), "--entropy")
    assert bad.returncode == 2 and "no policy distribution" in bad.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "bad.rrd").exists()


def test_with_vecnormalize_the_states_are_recorded_as_the_networks_see_them(tmp_path):
    """VecNormalize: the recorded states are the normalised observations the critic was given, so the
    recorded critic value is the critic of the recorded (state, action) — checked with the weights
    recorded at that step in the model's own critic class."""
    import copy

    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0), norm_obs=True, norm_reward=True)
    path = tmp_path / "norm.mcap"
    model = sb3.TD3(
        "MlpPolicy", env, learning_starts=100, seed=0, device="cpu", policy_kwargs={"net_arch": [16, 16]}
    )
    model.learn(300, callback=LandscapeCallback(path, weights_every=100, rrd=False))
    with open_recording(path) as rec:
        train = rec.scalars("train")
        steps, critics = rec.vectors("critic")
        assert "VecNormalize" in rec.config["user"]["normalization"]
    # raw Pendulum observations are (cos θ, sin θ, θ̇): cos² + sin² = 1 on every row; normalised ones not
    assert not np.allclose((train["state"][:, :2] ** 2).sum(axis=1), 1.0, atol=1e-3)
    critic = copy.deepcopy(model.policy.critic)
    for k in (1, len(steps) - 1):
        s = int(steps[k])
        x = torch.as_tensor(train["state"][s : s + 1], dtype=torch.float32)
        a = torch.as_tensor(train["action"][s : s + 1], dtype=torch.float32)
        with torch.no_grad():
            q1 = _load(critic, critics[k])(x, a)[0].item()
        assert train["critic_value"][s] == pytest.approx(q1, rel=1e-5, abs=1e-5), s


def test_truth_of_an_sb3_run_is_its_policy_s_own_return(learned, tmp_path, cli):
    """``--truth`` on an SB3 recording: at the plane's origin (the last checkpoint) the truth is the
    discounted return of that actor flown in a fresh Pendulum-v1 from the same resets, by SB3's own
    actor module with the recorded weights (independent of the recorded program)."""
    import copy

    import gymnasium as gym

    name, model, path = learned
    out = tmp_path / "truth.rrd"
    done = cli("analyze", path, "--truth", "--truth-probes", 2, "--resolution", 3, "--samples", 64,
               "--probes", 16, "--no-progress", "-o", out)  # fmt: skip
    assert done.returncode == 0, done.stderr
    arrays = np.load(out.with_suffix(".npz"))
    assert int(arrays["truth_horizon"]) == 200  # γ = 0.99 would take 688 steps; Pendulum ends at 200
    with open_recording(path) as rec:
        _, actors = rec.vectors("actor")
    actor = copy.deepcopy(model.actor if name == "TD3" else model.policy.actor)
    _load(actor, actors[-1])
    returns = []
    for seed in (0, 1):
        env = gym.make("Pendulum-v1")
        obs, _ = env.reset(seed=seed)
        total, discount = 0.0, 1.0
        for _ in range(200):
            with torch.no_grad():
                x = torch.as_tensor(obs[None], dtype=torch.float32)
                a = actor(x)[0].numpy() if name == "TD3" else actor(x, deterministic=True)[0].numpy()
            obs, reward, term, trunc, _ = env.step(np.clip(2.0 * a.astype(np.float64), -2.0, 2.0))
            total += discount * reward
            discount *= float(model.gamma)
            if term or trunc:
                break
        returns.append(total)
    np.testing.assert_allclose(
        arrays["truth_starts"][:, :2], [gym.make("Pendulum-v1").reset(seed=s)[0][:2] for s in (0, 1)]
    )
    assert float(arrays["truth_truth"][1, 1]) == pytest.approx(-np.mean(returns), rel=1e-4)


def test_the_callback_starts_a_watcher(tmp_path):
    """``LandscapeCallback(watch=[...])``: ``landscape watch`` follows the recording while SB3 learns."""
    path = tmp_path / "watched.mcap"
    model = sb3.TD3("MlpPolicy", "Pendulum-v1", learning_starts=100, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [16, 16]})  # fmt: skip
    watch = ["--no-final", "--every", "2", "--live-resolution", "5", "--poll", "0.1"]
    callback = LandscapeCallback(path, weights_every=50, rrd=False, watch=watch)
    model.learn(400, callback=callback)
    assert callback.recorder.watcher.wait(timeout=300) == 0
    log = path.with_suffix(".watch.log").read_text()
    assert "writing the final analysis" not in log  # --no-final
    assert "critic surface" in log and path.with_suffix(".watch.rrd").exists()
