"""analysis.hessian: Lanczos ends, Hutchinson's trace and the Hessian plane against exact answers.

The references are dense float64 Hessians (numpy.linalg.eigh) of the losses written out here with
the trainer's own torch modules (agents.networks) or the user's modules, not with the analyzer."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.sparse.linalg import eigsh
from torch import nn

from agents.networks import Actor, Critic, layout
from agents.recorder import ActorCriticRecorder
from analysis import AnalysisError, GridOptions, MLPSpec, Workspace, critic_landscape
from analysis.hessian import (
    DENSE_DIM,
    LANCZOS_TOL,
    HessianOperator,
    curvature,
    extreme_eigenpairs,
    hessian_plane,
    hessian_spectrum,
    hutchinson_trace,
)
from analysis.programs import Program, ProgramError, export_program
from telemetry import FieldSpec, Recorder, open_recording

#: Eigenvalues agree with the dense reference to this, relative to the spectrum's largest |λ|
#: (Lanczos stops at a residual of 1e-10 |θ|; both sides are float64).
RTOL = 1e-8
#: Hutchinson's estimate lies within this many standard errors of the exact trace.
TRACE_SIGMAS = 4.0
HIDDEN, MAX_TORQUE = 6, 0.5
STEPS = 240
CRITIC_STEPS = [0, 60, 120, 180, 239]
ACTOR_STEPS = [0, 100, 200, 239]


def _spread(n_total: int, n: int) -> np.ndarray:
    """The landscapes' sample rows, as docs/recording-format.md states them."""
    return np.unique(np.round(np.linspace(0, n_total - 1, min(n, n_total))).astype(np.int64))


def _call(module: nn.Module, flat: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
    """``module`` (float64) with its parameters taken from the flat vector, in parameter order."""
    params, offset = {}, 0
    for name, p in module.named_parameters():
        params[name] = flat[offset : offset + p.numel()].view(p.shape)
        offset += p.numel()
    assert offset == flat.numel()
    return torch.func.functional_call(module, params, inputs)


def _dense(f, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (ascending), eigenvectors (columns) and the matrix of the dense float64 Hessian."""
    h = torch.autograd.functional.hessian(f, torch.tensor(w, dtype=torch.float64)).numpy()
    values, vectors = np.linalg.eigh(0.5 * (h + h.T))
    return values, vectors, h


def _assert_spectrum(got_top, got_min, values: np.ndarray) -> None:
    scale = np.abs(values).max()
    k = len(got_top)
    np.testing.assert_allclose(got_top, values[::-1][:k], rtol=0, atol=RTOL * scale)
    assert got_min == pytest.approx(values[0], rel=0, abs=RTOL * scale)


# --- the generic core --------------------------------------------------------------------------------


def _quadratic(dim: int, eigenvalues: np.ndarray, seed: int = 0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
    a = (q * eigenvalues) @ q.T
    a = 0.5 * (a + a.T)
    b = rng.standard_normal(dim)
    at, bt = torch.tensor(a), torch.tensor(b)
    return a, lambda w: 0.5 * w @ at @ w + bt @ w


def test_lanczos_finds_both_ends_of_an_indefinite_quadratic():
    dim = 80  # above DENSE_DIM: the Lanczos path
    assert dim > DENSE_DIM
    eig = np.concatenate([[-7.5, -3.0], np.linspace(-1.0, 2.0, dim - 6), [4.0, 5.5, 9.0, 12.0]])
    a, f = _quadratic(dim, eig)
    exact = np.linalg.eigvalsh(a)
    w0 = np.random.default_rng(1).standard_normal(dim)
    result = curvature(f, w0, k=4, trace_probes=0)
    np.testing.assert_allclose(result.eigenvalues, exact[::-1][:4], rtol=1e-10)
    assert result.lambda_min == pytest.approx(-7.5, rel=1e-10)  # not the largest |λ| (12) or −12
    _, vectors = np.linalg.eigh(a)
    for i in range(4):  # unit eigenvectors, up to sign
        assert abs(result.eigenvectors[i] @ vectors[:, -1 - i]) == pytest.approx(1.0, abs=1e-8)
    assert abs(result.min_eigenvector @ vectors[:, 0]) == pytest.approx(1.0, abs=1e-8)
    w = torch.tensor(w0)
    assert result.value == pytest.approx(float(f(w)), rel=1e-12)
    assert np.isnan(result.trace)  # trace_probes=0: not estimated


def test_lambda_min_near_zero_costs_what_the_spectrums_scale_asks():
    """A positive semi-definite Hessian whose smallest eigenvalue is ~0 (a flat bottom): ARPACK's test
    relative to |θ| asks for a residual of ~1e-19 there; the shifted run stops at ~tol·λ_max."""
    dim = 300
    eig = np.concatenate([[1e-9], np.linspace(0.05, 1.0, dim - 1) ** 2 * 100])
    _, f = _quadratic(dim, eig, seed=2)
    op = HessianOperator(f, np.zeros(dim))
    (low,), _ = extreme_eigenpairs(op, 1, "SA")  # the top first (its products counted), then λ_min
    assert low == pytest.approx(1e-9, abs=RTOL * 100)
    shifted = op.products
    op.products = 0
    eigsh(op, k=1, which="SA", tol=LANCZOS_TOL, v0=np.random.default_rng(0).standard_normal(dim))
    assert shifted < op.products / 2


def test_hutchinson_is_exact_for_a_diagonal_hessian_and_within_its_error_otherwise():
    diagonal = np.linspace(-3.0, 5.0, 50)
    d = torch.tensor(diagonal)
    op = HessianOperator(lambda w: 0.5 * (d * w * w).sum(), np.ones(50))
    trace, stderr = hutchinson_trace(op, probes=5, seed=3)
    assert trace == pytest.approx(diagonal.sum(), abs=1e-12) and stderr == pytest.approx(0.0, abs=1e-12)

    a, f = _quadratic(60, np.linspace(-2.0, 6.0, 60), seed=4)
    trace, stderr = hutchinson_trace(HessianOperator(f, np.zeros(60)), probes=200, seed=5)
    assert stderr > 0.1  # off-diagonal entries make the probes disagree
    assert abs(trace - np.trace(a)) <= TRACE_SIGMAS * stderr
    with pytest.raises(AnalysisError, match="at least 2 probes"):
        hutchinson_trace(HessianOperator(f, np.zeros(60)), probes=1)


# --- the differentiable network paths --------------------------------------------------------------


def test_mlp_forward_is_differentiable_with_the_fast_paths_values():
    spec = MLPSpec.from_layout(layout("critic", HIDDEN, MAX_TORQUE))
    rng = np.random.default_rng(6)
    rows = torch.tensor(rng.standard_normal((3, spec.num_params)))
    x = torch.tensor(rng.standard_normal((20, 10)))
    for inputs, w in [(x, rows), (x[None], rows[:1])]:  # shared inputs; per-row inputs (GEMV output)
        fast_ws, grad_ws = Workspace(), Workspace()
        with torch.no_grad():
            fast = spec.forward(w, inputs, fast_ws).clone()
        w = w.clone().requires_grad_(True)
        out = spec.forward(w, inputs, grad_ws)
        assert torch.equal(out.detach(), fast)  # the same operations, bit for bit
        assert len(fast_ws._buffers) == 3 and not grad_ws._buffers  # fast path: into the workspace
        (g,) = torch.autograd.grad(out.sum(), w)
        assert torch.isfinite(g).all() and g.abs().sum() > 0


class _NormCritic(nn.Module):
    """A two-input critic that is not a plain MLP: concat, LayerNorm, ReLU and a residual block."""

    def __init__(self, obs: int = 3, act: int = 1, hidden: int = 8) -> None:
        super().__init__()
        self.inp = nn.Linear(obs + act, hidden)
        self.norm = nn.LayerNorm(hidden)
        self.block = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, x, a):
        h = torch.relu(self.norm(self.inp(torch.cat([x, a], dim=-1))))
        return self.out(h + torch.tanh(self.block(h)))


class _ScaledActor(nn.Module):
    """CleanRL's TD3 actor shape: tanh output mapped to the action box by registered buffers."""

    def __init__(self, obs: int = 3, act: int = 1, hidden: int = 8) -> None:
        super().__init__()
        self.fc1, self.fc_mu = nn.Linear(obs, hidden), nn.Linear(hidden, act)
        self.register_buffer("action_scale", torch.tensor([2.0]))
        self.register_buffer("action_bias", torch.tensor([0.25]))

    def forward(self, x):
        return torch.tanh(self.fc_mu(torch.relu(self.fc1(x)))) * self.action_scale + self.action_bias


def test_program_forward_in_float64_with_autograd_matches_the_module():
    torch.manual_seed(0)
    module = _NormCritic()
    program = Program.from_json(
        export_program(module, (torch.zeros(1, 3), torch.zeros(1, 1)), name="critic"), source="critic"
    )
    flat = torch.nn.utils.parameters_to_vector(module.parameters()).detach().double()[None]
    x, a = torch.randn(30, 3, dtype=torch.float64), torch.randn(30, 1, dtype=torch.float64)
    w = flat.clone().requires_grad_(True)
    got = program.forward(w, x, a)
    assert got.dtype == torch.float64 and got.requires_grad
    expected = _call(module.double(), flat[0], x, a)
    torch.testing.assert_close(got[0], expected, rtol=1e-12, atol=1e-12)  # float64 throughout
    (g,) = torch.autograd.grad(got.sum(), w)
    w_ref = flat[0].clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(_call(module, w_ref, x, a).sum(), w_ref)
    torch.testing.assert_close(g[0], g_ref, rtol=1e-12, atol=1e-12)
    with pytest.raises(ProgramError, match="direct evaluation"):
        program.forward(w, x, a, method="direct")
    with torch.no_grad():  # float32 without gradients: the direct evaluator, as before
        fast = program.forward(flat.float(), x.float(), a.float(), method="direct")
    torch.testing.assert_close(fast[0].double(), expected, rtol=1e-5, atol=1e-5)


# --- recordings ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mlp_run(tmp_path_factory) -> tuple[Path, dict]:
    """A recording of the trainer's networks (narrow): checkpoints of critic and actor at different
    steps, TD targets the critic fits badly (so its Hessian is indefinite)."""
    path = tmp_path_factory.mktemp("hess") / "mlp.mcap"
    rng = np.random.default_rng(7)
    x = rng.normal(size=(STEPS, 7))
    u = rng.uniform(-MAX_TORQUE, MAX_TORQUE, size=(STEPS, 3))
    y = rng.normal(size=STEPS) * 2.0 + x[:, 0]
    rec = Recorder(path, config={"task": {"dt": 0.01}})
    rec.add_step_stream(
        "train",
        [FieldSpec("state", (7,)), FieldSpec("action", (3,)), FieldSpec("td_target"), FieldSpec("td_error")],
    )
    weights = {}
    for name, steps in (("critic", CRITIC_STEPS), ("actor", ACTOR_STEPS)):
        lay = layout(name, HIDDEN, MAX_TORQUE)
        rec.add_vector_stream(name, lay["dim"], lay)
        base, drift = rng.normal(scale=0.6, size=(2, lay["dim"]))
        weights[name] = np.stack([base + 0.3 * t * drift for t in np.linspace(0, 1, len(steps))])
        weights[name] = weights[name].astype(np.float32)
    rec.start()
    for s in range(STEPS):
        rec.record_step("train", s, 0, s * 0.01, state=x[s], action=u[s], td_target=y[s], td_error=0.0)
    for name, steps in (("critic", CRITIC_STEPS), ("actor", ACTOR_STEPS)):
        for s, w in zip(steps, weights[name]):
            rec.record_vector(name, s, 0, s * 0.01, w)
    rec.close()
    with open_recording(path) as r:
        train = r.scalars("train")
    data = {k: torch.tensor(train[k], dtype=torch.float64) for k in ("state", "action", "td_target")}
    return path, {**data, "weights": weights}


def _critic_match(z: dict, rows: np.ndarray):
    critic = Critic(HIDDEN, MAX_TORQUE).double()
    x, u, y = z["state"][rows], z["action"][rows], z["td_target"][rows]
    return lambda w: ((_call(critic, w, x, u) - y) ** 2).mean()


@pytest.mark.slow
def test_critic_spectrum_equals_the_dense_hessian_of_the_match_loss(mlp_run):
    path, z = mlp_run
    with open_recording(path) as rec:
        final = hessian_spectrum(rec, "critic", k=3, samples=150)
        middle = hessian_spectrum(rec, "critic", step=150, k=3, samples=150)  # → the step-120 checkpoint
    rows = _spread(STEPS, 150)
    f = _critic_match(z, rows)
    for spectrum, index in ((final, -1), (middle, 2)):
        w = z["weights"]["critic"][index].astype(np.float64)
        values, vectors, h = _dense(f, w)
        assert spectrum.step == CRITIC_STEPS[index]
        assert values[0] < 0 < values[-1]  # indefinite: both ends matter
        _assert_spectrum(spectrum.eigenvalues, spectrum.lambda_min, values)
        assert spectrum.lambda_max == spectrum.eigenvalues[0]
        assert spectrum.ratio == pytest.approx(values[0] / values[-1], rel=1e-7)
        for i in range(3):
            assert abs(spectrum.eigenvectors[i] @ vectors[:, -1 - i]) == pytest.approx(1.0, abs=1e-6)
        assert abs(spectrum.min_eigenvector @ vectors[:, 0]) == pytest.approx(1.0, abs=1e-6)
        # the critic's trace is exact (its diagonal carried down the layers), not an estimate
        assert spectrum.trace_stderr == 0.0
        assert spectrum.trace == pytest.approx(np.trace(h), rel=1e-12, abs=1e-12 * np.abs(h).max())
        assert spectrum.loss == pytest.approx(float(f(torch.tensor(w))), rel=1e-12)
    np.testing.assert_array_equal(final.sample_steps, rows)  # the step of row i is i here
    assert final.network == final.stream == "critic" and final.critic_step is None
    assert "critic match loss" in final.description and "150" in final.description


def test_actor_spectrum_uses_the_critic_checkpoint_at_or_before_its_step(mlp_run):
    path, z = mlp_run
    rows = np.arange(0, STEPS, 3)
    with open_recording(path) as rec:
        spectrum = hessian_spectrum(rec, "actor", step=230, k=3, sample_rows=rows)
    # actor checkpoint at step 200; the critic as it was then: its checkpoint of step 180
    assert spectrum.step == 200 and spectrum.critic_step == 180
    actor, critic = Actor(HIDDEN, MAX_TORQUE).double(), Critic(HIDDEN, MAX_TORQUE).double()
    frozen = torch.tensor(z["weights"]["critic"][3], dtype=torch.float64)
    x = z["state"][rows]

    def f(w):
        return _call(critic, frozen, x, _call(actor, w, x)).mean()

    values, _, h = _dense(f, z["weights"]["actor"][2].astype(np.float64))
    _assert_spectrum(spectrum.eigenvalues, spectrum.lambda_min, values)
    assert abs(spectrum.trace - np.trace(h)) <= TRACE_SIGMAS * spectrum.trace_stderr
    np.testing.assert_array_equal(spectrum.sample_steps, rows)
    assert "step 180 frozen" in spectrum.description


def test_hessian_plane_is_spanned_by_the_top_two_eigenvectors(mlp_run):
    path, z = mlp_run
    with open_recording(path) as rec:
        plane = hessian_plane(rec, "critic", samples=150)
        spectrum = hessian_spectrum(rec, "critic", k=2, samples=150, trace_probes=0)
        land = critic_landscape(rec, GridOptions(resolution=3), samples=150, plane=plane)
    w = z["weights"]["critic"][-1].astype(np.float64)
    values, vectors, _ = _dense(_critic_match(z, _spread(STEPS, 150)), w)
    top = values[::-1]
    assert min(top[0] - top[1], top[1] - top[2]) > 1e-3 * top[0]  # the top two are well defined
    assert plane.kind == "hessian" and plane.directions.shape == (2, w.size)
    np.testing.assert_allclose(plane.directions @ plane.directions.T, np.eye(2), atol=1e-12)
    for i in range(2):
        assert abs(plane.directions[i] @ vectors[:, -1 - i]) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_array_equal(plane.origin, w)
    d = z["weights"]["critic"].astype(np.float64) - w
    np.testing.assert_allclose(plane.coords, d @ plane.directions.T, atol=1e-12)
    np.testing.assert_allclose(plane.coords[-1], 0.0, atol=0)
    assert np.all((plane.explained_variance_ratio >= 0) & (plane.explained_variance_ratio <= 1))
    # the landscape on it: its centre is the checkpoint's loss (float32 there, float64 here)
    assert land.values[1, 1] == pytest.approx(spectrum.loss, rel=1e-5)


def test_bad_input_is_refused_in_one_clear_line(mlp_run):
    path, _ = mlp_run
    with open_recording(path) as rec:
        with pytest.raises(AnalysisError, match="network must be 'critic' or 'actor', got 'policy'"):
            hessian_spectrum(rec, "policy")
        with pytest.raises(AnalysisError, match="no 'critic' checkpoint at or before step -1"):
            hessian_spectrum(rec, "critic", step=-1)
        with pytest.raises(AnalysisError, match="no 'critic2' weight vectors"):
            hessian_spectrum(rec, "critic", critic="critic2")
        with pytest.raises(AnalysisError, match="sample_rows must index the 240"):
            hessian_spectrum(rec, "critic", sample_rows=[0, STEPS])
        with pytest.raises(AnalysisError, match="k must be an integer from 1"):
            hessian_spectrum(rec, "critic", k=0)


# --- a user's networks, recorded as programs ---------------------------------------------------------


@pytest.fixture(scope="module")
def program_run(tmp_path_factory) -> tuple[Path, dict]:
    """A user's agent recorded by ActorCriticRecorder ("reward": the actor loss is negated), its
    weights moving a little between calls as if trained."""
    path = tmp_path_factory.mktemp("hess") / "user.mcap"
    torch.manual_seed(1)
    nets = {"actor": _ScaledActor(), "critic": _NormCritic()}
    obs = gym.spaces.Box(low=-2.0, high=2.0, shape=(3,), dtype=np.float32)
    act = gym.spaces.Box(low=-2.0, high=2.0, shape=(1,), dtype=np.float32)
    rng = np.random.default_rng(8)
    with ActorCriticRecorder(
        path, **nets, observation_space=obs, action_space=act, objective="reward", gamma=0.9,
        weights_every=25, rrd=False,
    ) as rec:  # fmt: skip
        for i in range(120):
            s, s2 = rng.normal(size=3), rng.normal(size=3)
            a = rng.uniform(-2, 2, size=1)
            rec.record(s, a, 0.0, s2, False, i == 119, td_target=float(np.sin(s[0]) + 3 * a[0] ** 2))
            with torch.no_grad():
                for module in nets.values():
                    for p in module.parameters():
                        p.add_(0.01 * torch.randn_like(p))
    with open_recording(path) as r:
        train = r.scalars("train")
        final = {name: r.vectors(name)[1][-1].astype(np.float64) for name in nets}
    data = {k: torch.tensor(train[k], dtype=torch.float64) for k in ("state", "action", "td_target")}
    return path, {**data, "final": final, "nets": {k: v.double() for k, v in nets.items()}}


def test_program_spectra_equal_the_dense_hessians_of_the_users_modules(program_run):
    path, z = program_run
    with open_recording(path) as rec:
        critic = hessian_spectrum(rec, "critic", k=3, samples=80)
        actor = hessian_spectrum(rec, "actor", k=3, probes=60)
    n = len(z["state"])
    rows = _spread(n, 80)
    x, a, y = z["state"][rows], z["action"][rows], z["td_target"][rows]
    q, pi = z["nets"]["critic"], z["nets"]["actor"]
    values, _, h = _dense(lambda w: ((_call(q, w, x, a)[:, 0] - y) ** 2).mean(), z["final"]["critic"])
    assert len(z["final"]["critic"]) > DENSE_DIM
    _assert_spectrum(critic.eigenvalues, critic.lambda_min, values)
    assert abs(critic.trace - np.trace(h)) <= TRACE_SIGMAS * critic.trace_stderr

    probes = z["state"][_spread(n, 60)]
    frozen = torch.tensor(z["final"]["critic"])
    values, _, h = _dense(
        lambda w: -_call(q, frozen, probes, _call(pi, w, probes)).mean(),  # a return, negated
        z["final"]["actor"],
    )
    _assert_spectrum(actor.eigenvalues, actor.lambda_min, values)
    assert abs(actor.trace - np.trace(h)) <= TRACE_SIGMAS * actor.trace_stderr
    assert "negated" in actor.description


def test_the_timelines_curvature_is_the_dense_hessian_of_each_windows_loss(mlp_run):
    """``--timeline K --hessian``: at each of the K checkpoints, λ_max, λ_min and the trace of the
    loss on that checkpoint's own window of samples (the actor's under the critic of its moment),
    against dense Hessians of the losses written out here (tolerance: the timeline's Lanczos
    tolerance, 1e-3, times the spectrum's largest |λ|)."""
    from analysis.timeline import HESSIAN_TOL, timeline

    path, z = mlp_run
    with open_recording(path) as rec:
        grid = GridOptions(resolution=5)
        plane = critic_landscape(rec, grid, samples=150).plane
        critic_tl = timeline(rec, "critic", 3, grid, plane=plane, samples=150, hessian=True)
    steps = np.arange(STEPS)  # the recorded train steps are 0..STEPS-1
    assert critic_tl.steps.tolist() == [CRITIC_STEPS[0], CRITIC_STEPS[2], CRITIC_STEPS[4]]
    for k, (lo, hi) in enumerate(critic_tl.windows):
        rows = np.flatnonzero((steps >= lo) & (steps <= hi))  # all of them: fewer than 512
        w = z["weights"]["critic"][[0, 2, 4][k]].astype(np.float64)
        values, _, h = _dense(_critic_match(z, rows), w)
        scale = np.abs(values).max()
        assert critic_tl.hessian["lambda_max"][k] == pytest.approx(values[-1], abs=HESSIAN_TOL * scale)
        assert critic_tl.hessian["lambda_min"][k] == pytest.approx(values[0], abs=HESSIAN_TOL * scale)
        assert critic_tl.hessian["ratio"][k] == pytest.approx(values[0] / values[-1], abs=1e-2)
        trace, stderr = critic_tl.hessian["trace"][k], critic_tl.hessian["trace_stderr"][k]
        assert stderr == 0.0 and trace == pytest.approx(np.trace(h), rel=1e-12, abs=1e-12 * np.abs(h).max())
    # the windows split the run between the checkpoints: no window sees the whole run
    assert critic_tl.windows[0][1] < CRITIC_STEPS[2] < critic_tl.windows[2][0]
