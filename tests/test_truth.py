"""True-cost surfaces (analysis.truth, analysis.rollouts) against independent references: the
discrete Lyapunov equation of a linear-quadratic problem, an exact critic's policy gradient, and a
high-accuracy integration of the spacecraft."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp
from scipy.linalg import solve_discrete_lyapunov
from torch import nn

import dynamics
from agents import ActorCriticRecorder
from agents.recorder import RecorderInputError
from analysis.errors import AnalysisError
from analysis.grids import GridOptions, actor_landscape
from analysis.networks import MLPSpec
from analysis.rollouts import RecordedEnv, fly_spacecraft
from analysis.truth import Judge, gradient_agreement, truth_landscape
from dynamics import AttitudeTask
from dynamics.linear import DEFAULT_A, DEFAULT_B, LinearQuadraticEnv
from telemetry import open_recording

A = np.array(DEFAULT_A)
B = np.array(DEFAULT_B)
GAMMA = 0.9
HORIZON = 150  # γ^150 ≈ 1e-7: the truncated sum is the infinite one to far below the tolerances
K_FINAL = np.array([[-1.0, -1.5]])  # a stabilising gain, u = K x


def lyapunov(K: np.ndarray) -> np.ndarray:
    """P with x'Px = Σ_t γ^t (x_t'Qx_t + u_t'Ru_t) under u = Kx (Q = R = I): P = M + γ A_cᵀ P A_c."""
    closed = A + B @ K
    return solve_discrete_lyapunov(np.sqrt(GAMMA) * closed.T, np.eye(2) + K.T @ K)


class ExactQ(nn.Module):
    """The action-value of u = K x (a return, so negated): −(x'x + u'u + γ (Ax + Bu)' P (Ax + Bu))."""

    def __init__(self, P: np.ndarray, r_weight: float = 1.0) -> None:
        super().__init__()
        for name, value in (("A", A), ("B", B)):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))
        self.P = nn.Parameter(torch.as_tensor(P, dtype=torch.float32))  # the critic's weights
        self.r_weight = r_weight

    def forward(self, obs, action):
        nxt = obs @ self.A.T + action @ self.B.T
        cost = (
            (obs * obs).sum(1)
            + self.r_weight * (action * action).sum(1)
            + GAMMA * ((nxt @ self.P) * nxt).sum(1)
        )
        return -cost.unsqueeze(1)


def record_lq(path, critic: nn.Module, steps: int = 12):
    """A recording on LinearQuadratic-v0 whose linear actor moves on a 2-D path ending at K_FINAL."""
    env = LinearQuadraticEnv()
    actor = nn.Linear(2, 1, bias=False)
    with ActorCriticRecorder(
        path, actor=actor, critic=critic, observation_space=env.observation_space,
        action_space=env.action_space, objective="reward", gamma=GAMMA, weights_every=1, rrd=False,
        env_id=dynamics.LQ_ENV_ID, env_kwargs={"max_steps": 400},
    ) as rec:  # fmt: skip
        obs, _ = env.reset(seed=0)
        for t in range(steps):
            s = (steps - 1 - t) / (steps - 1)
            gain = K_FINAL + s * np.array([[0.3, 0.1]]) + np.sin(3 * s) * np.array([[-0.05, 0.2]])
            with torch.no_grad():
                actor.weight.copy_(torch.as_tensor(gain, dtype=torch.float32))
                action = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
            nxt, reward, term, trunc, _ = env.step(action)
            rec.record(obs, action, reward, nxt, term, trunc)
            obs = nxt
    return path


def test_the_lq_truth_surface_is_the_discrete_lyapunov_solution(tmp_path):
    path = record_lq(tmp_path / "lq.mcap", ExactQ(lyapunov(K_FINAL)))
    with open_recording(path) as rec:
        actor = actor_landscape(rec, GridOptions(resolution=5))
        truth = truth_landscape(rec, actor, probes=4, horizon=HORIZON)
    assert truth.horizon == HORIZON and truth.starts.shape == (4, 2)
    aa, bb = np.meshgrid(truth.alphas, truth.betas, indexing="ij")
    gains = actor.plane.points(aa.ravel(), bb.ravel()).astype(np.float32).astype(np.float64)  # as flown
    expected = np.array([
        np.mean([x @ lyapunov(k.reshape(1, 2)) @ x for x in truth.starts]) for k in gains
    ]).reshape(aa.shape)  # fmt: skip
    # the actor is evaluated in float32 along the flight: agreement to ~1e-6 of the cost
    np.testing.assert_allclose(truth.truth, expected, rtol=2e-5)
    assert np.ptp(expected) > 0.05 * expected.mean()  # the plane does move the cost
    # the critic of the final gain, exact there: its view at the origin is the truth there
    centre = (2, 2)
    assert truth.critic[centre] == pytest.approx(truth.truth[centre], rel=1e-4)
    assert truth.rank_correlation > 0.5


def test_an_exact_critic_s_gradient_has_cosine_one_with_the_true_gradient(tmp_path):
    path = record_lq(tmp_path / "lq.mcap", ExactQ(lyapunov(K_FINAL)))
    with open_recording(path) as rec:
        judge = Judge.read(rec, probes=4, horizon=HORIZON)
        from analysis.recorded import checkpoints

        actor_ckpt, critic_ckpt = checkpoints(rec, "actor"), checkpoints(rec, "critic")
        directions = np.linalg.qr(np.random.default_rng(1).standard_normal((2, 2)))[0]
        g = gradient_agreement(judge, actor_ckpt.weights[-1], critic_ckpt.spec, critic_ckpt.weights[-1],
                               directions)  # fmt: skip
    # within the stated error of the central differences (and far below any real disagreement)
    assert abs(1.0 - g.cosine) <= g.error + 1e-7
    assert g.error < 1e-4
    np.testing.assert_allclose(g.critic, g.true, rtol=1e-3, atol=1e-6)


def test_a_wrong_critic_s_gradient_is_seen_to_disagree(tmp_path):
    """The check can fail: a critic that weighs the action 10x too much points elsewhere."""
    path = record_lq(tmp_path / "lq.mcap", ExactQ(lyapunov(K_FINAL), r_weight=10.0))
    with open_recording(path) as rec:
        judge = Judge.read(rec, probes=4, horizon=HORIZON)
        from analysis.recorded import checkpoints

        actor_ckpt, critic_ckpt = checkpoints(rec, "actor"), checkpoints(rec, "critic")
        directions = np.eye(2)
        g = gradient_agreement(judge, actor_ckpt.weights[-1], critic_ckpt.spec, critic_ckpt.weights[-1],
                               directions)  # fmt: skip
    assert 1.0 - g.cosine > 100 * (g.error + 1e-7)


def _reference_flight(x0, gain, bias, task: AttitudeTask, gamma: float, steps: int):
    """One greedy flight integrated by DOP853 to 1e-12 per control period (torque held), written
    here from the equations of motion: J ω̇ = M − ω × Jω, q̇ = ½ q ⊗ (0, ω)."""
    J = np.array(task.inertia)
    Jinv = np.linalg.inv(J)

    def rhs(_t, y, m):
        q, w = y[:4], y[4:]
        qdot = 0.5 * np.array([
            -q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
            q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
            q[0] * w[1] + q[3] * w[0] - q[1] * w[2],
            q[0] * w[2] + q[1] * w[1] - q[2] * w[0],
        ])  # fmt: skip
        return np.concatenate([qdot, Jinv @ (m - np.cross(w, J @ w))])

    y, total, terminated = np.array(x0, float), 0.0, False
    for t in range(steps):
        m = np.clip(task.max_torque * np.tanh(gain @ y + bias), -task.max_torque, task.max_torque)
        y = solve_ivp(rhs, (0, task.dt), y, args=(m,), method="DOP853", rtol=1e-12, atol=1e-13).y[:, -1]
        y[:4] /= np.linalg.norm(y[:4])
        error = 2 * np.arctan2(np.linalg.norm(y[1:4]), abs(y[0]))
        terminated = error > task.attitude_limit or np.linalg.norm(y[4:]) > task.rate_limit
        cost = task.k_att * (1 - y[0] ** 2) + task.k_rate * y[4:] @ y[4:] + task.k_torque * m @ m
        total += gamma**t * (cost + (task.terminal_penalty if terminated else 0.0))
        if terminated:
            return total, y, t + 1, True
    return total, y, steps, False


def test_a_spacecraft_flight_equals_an_independent_high_accuracy_integration():
    task = AttitudeTask(max_steps=400)
    spec = MLPSpec(sizes=[7, 3], output_activation="tanh", output_scale=task.max_torque,
                   input_scale=np.ones(7, np.float32))  # fmt: skip
    pd = np.zeros((3, 7))
    pd[:, 1:4], pd[:, 4:] = -4.0 * np.eye(3), -3.0 * np.eye(3)  # quaternion feedback, saturating
    push = np.zeros((3, 7))  # no feedback, a constant torque that tumbles it past the limit
    bias_push = np.array([2.0, -1.0, 1.5])
    rows = np.stack([np.concatenate([pd.ravel(), np.zeros(3)]), np.concatenate([push.ravel(), bias_push])])
    q0 = dynamics.axis_angle_quaternion(np.array([1.0, -0.5, 0.2]), np.deg2rad(40.0))
    starts = np.stack([np.concatenate([q0, [0.02, -0.01, 0.03]]), np.concatenate([q0, [2.5, 1.5, -1.5]])])
    flights = fly_spacecraft(spec, torch.as_tensor(rows), starts, task, gamma=0.99, horizon=150)
    for g, (gain, bias) in enumerate([(pd, np.zeros(3)), (push, bias_push)]):
        for s, x0 in enumerate(starts):
            total, final, steps, terminated = _reference_flight(x0, gain, bias, task, 0.99, 150)
            assert flights.steps[g, s] == steps and flights.terminated[g, s] == terminated
            assert flights.cost[g, s] == pytest.approx(total, rel=1e-8)
            np.testing.assert_allclose(flights.final[g, s], final, atol=1e-8)
    assert flights.terminated[:, 1].all() and not flights.terminated[:, 0].any()  # both endings covered


def test_the_recorded_environment_round_trips(tmp_path):
    import gymnasium as gym

    env = gym.make("Pendulum-v1", g=9.5)
    actor = nn.Sequential(nn.Linear(3, 1))
    critic = _Critic(3, 1)
    with ActorCriticRecorder(
        tmp_path / "p.mcap", actor=actor, critic=critic, observation_space=env.observation_space,
        action_space=env.action_space, objective="reward", gamma=0.99, rrd=False,
        env_id="Pendulum-v1", env_kwargs={"g": 9.5}, env_action_scale=2.0,
    ):  # fmt: skip
        pass
    with open_recording(tmp_path / "p.mcap") as rec:
        recorded = RecordedEnv.of(rec)
    assert recorded.id == "Pendulum-v1" and recorded.kwargs == {"g": 9.5}
    np.testing.assert_array_equal(recorded.action_scale, [2.0])
    np.testing.assert_array_equal(recorded.action_bias, [0.0])


class _Critic(nn.Module):
    def __init__(self, obs: int, act: int) -> None:
        super().__init__()
        self.net = nn.Linear(obs + act, 1)

    def forward(self, obs, action):
        return self.net(torch.cat([obs, action], 1))


def test_an_unregistered_environment_is_refused_when_recording_starts(tmp_path):
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    with pytest.raises(RecorderInputError, match="'NoSuchEnv-v0' is not registered with gymnasium"):
        ActorCriticRecorder(
            tmp_path / "p.mcap", actor=nn.Linear(3, 1), critic=_Critic(3, 1),
            observation_space=env.observation_space, action_space=env.action_space, objective="reward",
            gamma=0.99, env_id="NoSuchEnv-v0",
        )  # fmt: skip
    assert not (tmp_path / "p.mcap").exists()


@pytest.mark.parametrize(
    ("env", "message"),
    [
        (None, "does not state its environment"),
        ({"id": "NoSuchEnv-v0"}, "'NoSuchEnv-v0' is not registered with gymnasium"),
        ({"id": "os:system"}, "'os:system' is not registered"),  # a module: id would import code
    ],
)
def test_truth_without_a_registered_environment_is_refused_in_one_line(env, message, tmp_path, cli):
    from test_hostile_metadata import tampered_writes

    path = tmp_path / "lq.mcap"
    if env is None:
        import gymnasium as gym

        space = gym.make("Pendulum-v1")
        with ActorCriticRecorder(
            path, actor=nn.Linear(3, 1), critic=_Critic(3, 1), observation_space=space.observation_space,
            action_space=space.action_space, objective="reward", gamma=0.99, rrd=False, weights_every=1,
        ) as rec:  # fmt: skip
            for _ in range(4):
                rec.record(np.zeros(3), np.zeros(1), 0.0, np.zeros(3), False, False)
    else:

        def forge(run: dict) -> dict:
            return {**run, "config": json.dumps({**json.loads(run["config"]), "env": env})}

        with tampered_writes(run=forge):
            record_lq(path, ExactQ(lyapunov(K_FINAL)))
    before = path.read_bytes()
    out = tmp_path / "out.rrd"
    done = cli("analyze", path, "--truth", "--resolution", "3", "--no-progress", "-o", out)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert str(path) in lines[0] and message in lines[0]
    assert path.read_bytes() == before and not out.exists()


def test_the_truth_options_are_checked():
    with pytest.raises(AnalysisError, match="stride of 2 does not divide"):
        from analysis.truth import strided

        strided(np.zeros(7), 2)


def test_analyze_truth_writes_the_views_arrays_and_report(tmp_path, cli):
    from agents.config import VARIANTS
    from agents.train import output_paths, train_agents

    config = VARIANTS["target"].replace(actor_freeze_steps=50, actor_every=2)
    (agent,) = output_paths(tmp_path, [config], [0])
    train_agents([agent], episodes=2, steps=200, weights_every=40, progress=False, rrd=False)
    out = tmp_path / "a.rrd"
    done = cli("analyze", agent.path, "--truth", "--truth-probes", 8, "--timeline", 3, "--starts", 4,
               "--resolution", 9, "--samples", 64, "--probes", 16, "--no-progress", "-o", out)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "critic vs truth: rank correlation" in done.stdout and "random starts:" in done.stdout
    arrays = np.load(out.with_suffix(".npz"))
    assert arrays["truth_truth"].shape == (9, 9) == arrays["truth_critic"].shape
    np.testing.assert_array_equal(arrays["truth_difference"], arrays["truth_critic"] - arrays["truth_truth"])
    assert arrays["truth_starts"].shape == (8, 7) and int(arrays["truth_horizon"]) == 135  # γ = 0.95
    assert arrays["truth_along_steps"].shape == (3,) and arrays["starts_success"].shape == (4,)
    # the truth at the plane's origin (the final actor) is the final checkpoint's truth
    assert arrays["truth_truth"][4, 4] == pytest.approx(float(arrays["truth_checkpoint_truth"][-1]), rel=1e-6)
    report = out.with_suffix(".md").read_text()
    assert "## Critic vs truth on the actor's plane" in report and "## From random start states" in report
    verify = subprocess.run(["rerun", "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run(["rerun", "rrd", "print", str(out)], capture_output=True, text=True).stdout
    for entity in ("truth/critic_view/surface", "truth/true_cost/surface", "truth/difference/surface",
                   "truth/shapes/truth", "truth/along_training/cosine"):  # fmt: skip
        assert entity in printed


class _Spans:
    """An executor that cuts the grid into 3 spans and computes them here: what Ray tasks get."""

    parts = 3

    def __init__(self) -> None:
        self.items = 0

    def map(self, fn, shared, items):
        self.items += len(items)
        return [fn(*shared, *item) for item in items]


def test_the_truth_in_spans_of_an_executor_is_the_same_to_the_bit(tmp_path, monkeypatch):
    path = record_lq(tmp_path / "lq.mcap", ExactQ(lyapunov(K_FINAL)))
    monkeypatch.setattr("analysis.truth.GYM_ENVS", 10)  # 5 grid rows × 2 starts a chunk: 5 chunks
    spans = _Spans()
    with open_recording(path) as rec:
        actor = actor_landscape(rec, GridOptions(resolution=5))
        here = truth_landscape(rec, actor, probes=2, horizon=40)
        there = truth_landscape(rec, actor, probes=2, horizon=40, executor=spans)
    assert spans.items > 1
    np.testing.assert_array_equal(here.truth, there.truth)
    np.testing.assert_array_equal(here.critic, there.critic)
    np.testing.assert_array_equal(here.starts, there.starts)
