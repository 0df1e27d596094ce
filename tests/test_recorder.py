"""agents.recorder.ActorCriticRecorder: a user's actor-critic loop recorded transition by transition."""

from __future__ import annotations

import base64
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from agents.recorder import ActorCriticRecorder, RecorderInputError
from analysis.programs import Program, ProgramError
from telemetry import open_recording

RERUN = [sys.executable, "-m", "rerun"]
OBS = gym.spaces.Box(low=np.float32([-1, -1, -8]), high=np.float32([1, 1, 8]), dtype=np.float32)
ACT = gym.spaces.Box(low=-2.0, high=2.0, shape=(1,), dtype=np.float32)
GAMMA = 0.9


class QNetwork(nn.Module):
    """CleanRL's two-input critic, narrow."""

    def __init__(self, hidden: int = 8) -> None:
        super().__init__()
        self.fc1 = nn.Linear(4, hidden)
        self.fc2 = nn.Linear(hidden, 1)

    def forward(self, x, a):
        return self.fc2(F.relu(self.fc1(torch.cat([x, a], 1))))


class Actor(nn.Module):
    """CleanRL's actor with its action_scale / action_bias buffers, narrow."""

    def __init__(self, hidden: int = 8) -> None:
        super().__init__()
        self.fc1 = nn.Linear(3, hidden)
        self.fc_mu = nn.Linear(hidden, 1)
        self.register_buffer("action_scale", torch.tensor([2.0]))
        self.register_buffer("action_bias", torch.tensor([0.25]))

    def forward(self, x):
        return torch.tanh(self.fc_mu(F.relu(self.fc1(x)))) * self.action_scale + self.action_bias


class Branchy(nn.Module):
    """Data-dependent control flow: torch.export cannot trace it."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 1)

    def forward(self, x):
        return self.fc(x) if float(x.sum()) > 0 else -self.fc(x)


def _nets(seed: int = 0) -> dict[str, nn.Module]:
    torch.manual_seed(seed)
    return dict(
        actor=Actor(),
        critic=QNetwork(),
        critic2=QNetwork(),
        target_actor=Actor(),
        target_critic=QNetwork(),
        target_critic2=QNetwork(),
    )


def _recorder(path, nets, **kw) -> ActorCriticRecorder:
    options = dict(observation_space=OBS, action_space=ACT, objective="reward", gamma=GAMMA, rrd=False)
    options.update(kw)
    return ActorCriticRecorder(path, **nets, **options)


def _transitions(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s, s2 = rng.normal(size=3), rng.normal(size=3)
        out.append((s, rng.uniform(-2, 2, size=1), float(rng.normal()), s2, i == 1, i == 2))
    return out


def _program(recording, name: str) -> dict:
    """The program recorded for a network: the ``program/<name>.json`` attachment its layout names."""
    return json.loads(recording.attachment(recording.layouts[name]["program"]))


def _q(net, s, a) -> float:
    with torch.no_grad():
        return float(
            net(
                torch.tensor(np.array([s]), dtype=torch.float32),
                torch.tensor(np.array([a]), dtype=torch.float32),
            )
        )


def _pi(net, s) -> np.ndarray:
    with torch.no_grad():
        return net(torch.tensor(np.array([s]), dtype=torch.float32))[0].numpy()


@pytest.mark.parametrize(
    "kind", ["plain", "targets", "twins-reward", "twins-cost", "twins-no-targets"], ids=lambda k: k
)
def test_td_target_equals_one_computed_by_hand(tmp_path, kind):
    every = _nets()
    chosen = {
        "plain": ["actor", "critic"],
        "targets": ["actor", "critic", "target_actor", "target_critic"],
        "twins-reward": list(every),
        "twins-cost": list(every),
        "twins-no-targets": ["actor", "critic", "critic2"],
    }[kind]
    nets = {k: every[k] for k in chosen}
    objective = "cost" if kind == "twins-cost" else "reward"
    data = _transitions(4)
    with _recorder(tmp_path / "r.mcap", nets, objective=objective) as rec:
        for s, a, r, s2, term, trunc in data:
            rec.record(s, a, r, s2, term, trunc)
    pi_bar = nets.get("target_actor", nets["actor"])
    q_bars = [nets.get("target_critic", nets["critic"])]
    if "critic2" in nets:
        q_bars.append(nets.get("target_critic2", nets["critic2"]))
    pick = max if objective == "cost" else min
    with open_recording(tmp_path / "r.mcap") as recording:
        train = recording.scalars("train")
        config = recording.config
    for i, (s, a, r, s2, term, _) in enumerate(data):
        a2 = _pi(pi_bar, s2)
        q_next = pick(_q(q, s2, a2) for q in q_bars)
        expected = np.float32(r) + np.float32(GAMMA) * np.float32(1.0 - term) * np.float32(q_next)
        assert train["td_target"][i] == pytest.approx(float(expected), rel=1e-6, abs=1e-6)
        assert train["critic_value"][i] == pytest.approx(_q(nets["critic"], s, a), rel=1e-6, abs=1e-7)
        assert train["td_error"][i] == train["td_target"][i] - train["critic_value"][i]
        np.testing.assert_array_equal(train["state"][i], s)
        np.testing.assert_array_equal(train["next_state"][i], s2)
    assert train["reward"].tolist() == [d[2] for d in data]
    assert train["terminal"].tolist() == [False, True, False, False]
    assert train["truncated"].tolist() == [False, False, True, False]
    # the truncated transition (i = 2) bootstraps: its target is not the bare reward
    assert train["td_target"][2] != pytest.approx(data[2][2])
    assert train["td_target"][1] == pytest.approx(data[1][2], rel=1e-6)  # terminated: y = r
    assert config["objective"] == objective and config["networks"] == chosen
    assert "computed" in config["td_target"]


def test_given_td_target_and_critic_value_are_recorded_as_given(tmp_path):
    with _recorder(tmp_path / "r.mcap", _nets()) as rec:
        rec.record(np.zeros(3), np.zeros(1), 1.0, np.ones(3), False, False, td_target=5.0, critic_value=2.0)
        rec.record(
            np.zeros((1, 3)), np.zeros((1, 1)), [1.0], np.ones((1, 3)), [False], [False],
            td_target=torch.tensor([[np.inf]]), critic_value=np.array([3.0]),
        )  # fmt: skip
    with open_recording(tmp_path / "r.mcap") as recording:
        train = recording.scalars("train")
    assert train["td_target"].tolist() == [5.0, np.inf]
    assert train["critic_value"].tolist() == [2.0, 3.0]
    assert train["td_error"].tolist() == [3.0, np.inf]  # non-finite values are recorded


def test_vector_env_batches_are_per_transition_rows_with_env_and_per_env_episodes(tmp_path):
    steps_per_episode, calls = 5, 12
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make("Pendulum-v1", max_episode_steps=steps_per_episode) for _ in range(2)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    nets = _nets()
    rewards = []
    with _recorder(tmp_path / "v.mcap", nets, weights_every=7, dt=0.05) as rec:
        obs, _ = envs.reset(seed=3)
        envs.action_space.seed(3)
        for _ in range(calls):
            actions = envs.action_space.sample()
            next_obs, r, term, trunc, infos = envs.step(actions)
            real = next_obs.copy()
            for i in np.flatnonzero(infos.get("_final_obs", np.zeros(2, bool))):
                real[i] = infos["final_obs"][i]
            rec.record(obs, actions, r, real, term, trunc)
            rewards.append(r)
            obs = next_obs
            with torch.no_grad():  # the weights move between calls
                for p in nets["actor"].parameters():
                    p.add_(0.01)
    envs.close()
    rewards = np.array(rewards)  # (calls, 2)
    with open_recording(tmp_path / "v.mcap") as recording:
        train = recording.scalars("train")
        episodes = recording.scalars("episodes")
        vsteps, _ = recording.vectors("actor")
    assert train["step"].tolist() == list(range(2 * calls))
    assert train["env"].tolist() == [0, 1] * calls
    k = np.arange(calls)
    assert train["episode"].tolist() == np.repeat(k // steps_per_episode, 2).tolist()
    np.testing.assert_allclose(train["sim_time"], np.repeat((k % steps_per_episode) * 0.05, 2))
    np.testing.assert_array_equal(train["reward"], rewards.reshape(-1))
    assert train["truncated"].tolist() == np.repeat(k % steps_per_episode == 4, 2).tolist()
    # two episodes per env ended: at calls 4 and 9, env 0 then env 1
    assert episodes["step"].tolist() == [8, 9, 18, 19]
    assert episodes["env"].tolist() == [0, 1, 0, 1]
    assert episodes["episode"].tolist() == [0, 0, 1, 1]
    assert episodes["steps"].tolist() == [5] * 4
    assert episodes["terminated"].tolist() == [False] * 4
    np.testing.assert_allclose(episodes["sim_time"], 0.25)
    for j, (env, first) in enumerate([(0, 0), (1, 0), (0, 5), (1, 5)]):
        assert episodes["total_reward"][j] == pytest.approx(rewards[first : first + 5, env].sum())
        td = train["td_error"][(train["env"] == env) & (train["episode"] == j // 2)]
        assert episodes["mean_td"][j] == pytest.approx(td.mean())
        assert episodes["std_td"][j] == pytest.approx(td.std())
        assert episodes["mean_abs_td"][j] == pytest.approx(np.abs(td).mean())
    # one vector per call at most, at the last qualifying step of it: 0 (first), 7, 9 (episode
    # ends 8 and 9), 14, 19 (ends 18, 19; 21 is a multiple of 7 too)
    assert vsteps.tolist() == [0, 7, 9, 14, 19, 21]


def test_weights_read_back_bit_exact_and_buffers_are_in_the_program(tmp_path):
    nets = _nets()
    opt = torch.optim.SGD([p for n in nets.values() for p in n.parameters()], lr=0.1)
    expected: dict[str, list[np.ndarray]] = {name: [] for name in nets}
    steps = []
    with _recorder(tmp_path / "w.mcap", nets, weights_every=3) as rec:
        for step, (s, a, r, s2, term, trunc) in enumerate(_transitions(10)):
            if step % 3 == 0 or term or trunc:
                steps.append(step)
                for name, net in nets.items():
                    expected[name].append(
                        torch.nn.utils.parameters_to_vector(net.parameters()).detach().numpy()
                    )
            rec.record(s, a, r, s2, term, trunc)
            opt.zero_grad()
            loss = (
                nets["actor"](torch.ones(2, 3)).sum()
                + nets["critic"](torch.ones(2, 3), torch.ones(2, 1)).sum()
            )
            loss.backward()
            opt.step()
    programs = {}
    with open_recording(tmp_path / "w.mcap") as recording:
        layouts = recording.layouts
        metadata = recording.metadata
        for name, net in nets.items():
            got_steps, got = recording.vectors(name)
            assert got.dtype == np.float32
            assert got_steps.tolist() == steps
            np.testing.assert_array_equal(got, np.stack(expected[name]))  # bit-exact
            layout = layouts[name]
            assert layout["kind"] == "program" and layout["network"] == name
            assert layout["program"] == f"program/{name}.json" and layout["dtype"] == "float32"
            assert layout["inputs"] == (["state"] if name.endswith("actor") else ["state", "action"])
            names = [t["name"] for t in layout["tensors"]]
            assert names == [n for n, _ in net.named_parameters()]
            assert layout["dim"] == sum(p.numel() for p in net.parameters()) == got.shape[1]
            program = programs[name] = _program(recording, name)
            assert program["tensors"] == layout["tensors"] and program["dim"] == layout["dim"]
    assert metadata["producer"] == "agents.recorder"
    # the buffers are constants of the actor's program, with their values
    buffers = {
        p["target"]: np.frombuffer(base64.b64decode(p["data"]), dtype="<f4")
        for p in programs["actor"]["placeholders"]
        if p["kind"] == "buffer"
    }
    assert buffers == {"action_scale": pytest.approx([2.0]), "action_bias": pytest.approx([0.25])}
    # and the program evaluates the recorded weights like the module (last checkpoint, no code of ours)
    program = Program.from_json(json.loads(json.dumps(programs["actor"])), source="test")
    x = torch.randn(5, 3)
    weights = torch.from_numpy(np.stack(expected["actor"])[-1:])
    torch.nn.utils.vector_to_parameters(weights[0], nets["actor"].parameters())
    with torch.no_grad():
        torch.testing.assert_close(program.forward(weights, x)[0], nets["actor"](x))


def test_config_archives_spaces_user_config_and_rule(tmp_path):
    with _recorder(tmp_path / "c.mcap", _nets(), config={"lr": 3e-4}, dt=0.05, seed=7) as rec:
        rec.record(np.zeros(3), np.zeros(1), 0.0, np.zeros(3), False, False)
    with open_recording(tmp_path / "c.mcap") as recording:
        config = json.loads(recording.attachment("config.json"))
        assert recording.seed == 7
    assert config["user"] == {"lr": 3e-4} and config["gamma"] == GAMMA
    assert config["task"] == {"dt": 0.05, "time_unit": "s"}
    with _recorder(tmp_path / "d.mcap", _nets()) as rec:  # no dt: sim_time counts steps, and says so
        rec.record(np.zeros(3), np.zeros(1), 0.0, np.zeros(3), False, False)
    with open_recording(tmp_path / "d.mcap") as recording:
        assert recording.config["task"] == {"dt": 1.0, "time_unit": "steps"}
    assert config["observation_space"]["shape"] == [3] and config["observation_space"]["high"] == [1, 1, 8]
    assert config["action_space"]["low"] == [-2.0] and config["weights_every"] == 1000
    assert config["networks"] == list(_nets())
    assert "min(target_critic, target_critic2)(s', target_actor(s'))" in config["td_target"]


def test_unexportable_module_fails_at_start_and_creates_no_file(tmp_path):
    nets = _nets()
    nets["actor"] = Branchy()
    with pytest.raises(ProgramError, match="actor") as info:
        _recorder(tmp_path / "x.mcap", nets, rrd=True)
    assert "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (
            (np.zeros(4), np.zeros(1), 0.0, np.zeros(3), False, False),
            r"obs has shape \(4,\), expected \(3,\)",
        ),
        (
            (np.zeros(3), np.zeros(2), 0.0, np.zeros(3), False, False),
            r"action has shape \(2,\), expected \(1,\)",
        ),
        ((np.zeros((2, 3)), np.zeros((3, 1)), [0, 0], np.zeros((2, 3)), [0, 0], [0, 0]), r"\(3, 1\)"),
        ((np.zeros(3), np.zeros(1), [0.0, 1.0], np.zeros(3), False, False), r"reward has shape \(2,\)"),
    ],
)
def test_transitions_that_do_not_match_the_spaces_are_refused_naming_the_shapes(tmp_path, args, match):
    with _recorder(tmp_path / "s.mcap", _nets()) as rec, pytest.raises(RecorderInputError, match=match):
        rec.record(*args)


def test_bad_options_are_one_line_errors(tmp_path):
    with pytest.raises(RecorderInputError, match="objective must be 'reward' or 'cost', got 'rewards'"):
        _recorder(tmp_path / "o.mcap", _nets(), objective="rewards")
    with pytest.raises(RecorderInputError, match="gymnasium Box"):
        _recorder(tmp_path / "o.mcap", _nets(), action_space=gym.spaces.Discrete(3))
    assert issubclass(RecorderInputError, ValueError)
    assert list(tmp_path.iterdir()) == []


def test_the_rrd_passes_rerun_verify(tmp_path):
    with _recorder(tmp_path / "r.mcap", _nets(), rrd=True, weights_every=2) as rec:
        for s, a, r, s2, term, trunc in _transitions(6):
            rec.record(s, a, r, s2, term, trunc)
    out = subprocess.run([*RERUN, "rrd", "verify", str(tmp_path / "r.rrd")], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_inspect_and_recover_work_on_a_user_recording_and_the_recovered_copy_analyses(tmp_path, cli):
    import shutil

    path = tmp_path / "r.mcap"
    with _recorder(path, _nets(), weights_every=3) as rec:
        for s, a, r, s2, term, trunc in _transitions(40, seed=2):
            rec.record(s, a, r, s2, term, trunc)

    shown = cli("inspect", str(path))
    assert shown.returncode == 0, shown.stderr
    assert "/vectors/critic2" in shown.stdout and "program/critic2.json" in shown.stdout
    # a writer killed mid-run: cut the file, recover it, and the programs travel with the copy
    cut = tmp_path / "cut.mcap"
    shutil.copy(path, cut)
    with open(cut, "r+b") as f:
        f.truncate(int(path.stat().st_size * 0.95))
    fixed = tmp_path / "fixed.mcap"
    assert cli("recover", str(cut), "-o", str(fixed)).returncode == 0
    with open_recording(fixed) as r:
        assert json.loads(r.attachment("program/critic.json")) == _program(r, "critic")
    done = cli("analyze", str(fixed), "--resolution", "5", "--samples", "32", "--probes", "16")
    assert done.returncode == 0, done.stderr


def test_a_policy_distribution_needs_the_actors_parameters_and_alpha_each_step(tmp_path):
    class Gaussian(nn.Module):  # SAC's (mean, log_std) from one body
        def __init__(self, body: nn.Module) -> None:
            super().__init__()
            self.body = body

        def forward(self, x):
            out = self.body(x)
            return out[:, :1], out[:, 1:].clamp(-5, 2)

    class Mean(nn.Module):
        def __init__(self, body: nn.Module) -> None:
            super().__init__()
            self.body = body

        def forward(self, x):
            return torch.tanh(self.body(x)[:, :1])

    body = nn.Linear(3, 2)
    common = dict(critic=QNetwork(), observation_space=OBS, action_space=ACT, objective="reward", gamma=GAMMA)
    with pytest.raises(RecorderInputError, match="actor's parameters"):
        other = Gaussian(nn.Linear(3, 2))  # the same shapes, other tensors
        ActorCriticRecorder(tmp_path / "a.mcap", actor=Mean(body), policy_distribution=other, **common)
    assert not (tmp_path / "a.mcap").exists()
    with pytest.raises(RecorderInputError, match="action_scale"):
        ActorCriticRecorder(tmp_path / "b.mcap", actor=Mean(body), policy_distribution=Gaussian(body),
                            action_scale=[1.0, 2.0], **common)  # fmt: skip
    path = tmp_path / "c.mcap"
    with ActorCriticRecorder(path, actor=Mean(body), policy_distribution=Gaussian(body), action_scale=2.0,
                             rrd=False, **common) as rec:  # fmt: skip
        s, a = np.zeros(3, np.float32), np.zeros(1, np.float32)
        with pytest.raises(RecorderInputError, match="entropy_coef is required"):
            rec.record(s, a, 0.0, s, False, False)
        rec.record(s, a, 0.0, s, False, False, entropy_coef=0.2)
        rec.record(s, a, 0.0, s, True, False, entropy_coef=torch.tensor(0.1, dtype=torch.float64))
    with open_recording(path) as recording:
        np.testing.assert_array_equal(recording.scalars("train")["entropy_coef"], [0.2, 0.1])
        dist = recording.layouts["actor"]["distribution"]
        assert dist["action_scale"] == [2.0] and dist["action_bias"] == [0.0]
        assert dist["program"] in recording.attachment_names


@pytest.mark.parametrize("mode", ["NEXT_STEP", "SAME_STEP", "DISABLED"])
def test_a_vector_envs_transitions_are_recorded_as_the_loop_learns_them_in_every_autoreset_mode(
    tmp_path, mode
):
    """A real gymnasium vector env in each autoreset mode: the recorded transitions are exactly the
    ones the loop would train on (NEXT_STEP's reset steps, final observation → reset observation,
    are none of them)."""
    gym = pytest.importorskip("gymnasium")
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.make("Pendulum-v1", max_episode_steps=7)] * 2,
        autoreset_mode=getattr(gym.vector.AutoresetMode, mode),
    )
    rng = np.random.default_rng(0)
    learned = []  # (s, a, r, s') of each env, in the loop's order
    resets = 0  # NEXT_STEP's steps that only reset an env
    obs, _ = envs.reset(seed=3)
    ended = np.zeros(2, bool)
    path = tmp_path / "r.mcap"
    with _recorder(path, _nets(), weights_every=5) as rec:
        for _ in range(30):
            actions = rng.uniform(-2, 2, size=(2, 1)).astype(np.float32)
            next_obs, rewards, terms, truncs, infos = envs.step(actions)
            real_next = next_obs.copy()
            if mode == "SAME_STEP" and "_final_obs" in infos:
                for i in np.flatnonzero(infos["_final_obs"]):
                    real_next[i] = infos["final_obs"][i]
            rec.record(obs, actions, rewards, real_next, terms, truncs)
            for i in range(2):
                if mode == "NEXT_STEP" and ended[i]:  # that step only reset env i
                    resets += 1
                else:
                    learned.append((obs[i], actions[i], rewards[i], real_next[i]))
            ended = terms | truncs
            obs = next_obs
            if mode == "DISABLED" and ended.any():
                obs, _ = envs.reset(options={"reset_mask": ended})
    envs.close()
    assert rec.autoreset_steps == resets and (resets > 0) == (mode == "NEXT_STEP")
    with open_recording(path) as r:
        train = r.scalars("train")
    assert len(train["step"]) == len(learned)
    for column, k in (("state", 0), ("action", 1), ("reward", 2), ("next_state", 3)):
        want = np.array([np.asarray(t[k], np.float64).reshape(-1) for t in learned])
        np.testing.assert_array_equal(
            train[column].reshape(len(learned), -1), want.astype(train[column].dtype)
        )
    assert np.abs(np.diff(train["state"], axis=0)).max() < 10  # no jump from a final to a reset state
