"""Does the critic tell the actor the truth? The true cost of each policy on the actor's plane,
beside the critic's view of it.

The paper's actor landscape is the critic's view, mean_x Ĵ(x, π_w(x)) under the frozen final critic.
Here, on the same plane and grid, each policy π_w is flown greedily (:mod:`analysis.rollouts`) from
the same start states, and its true discounted cost-to-go mean_x Σ_t γ^t c_t is measured, in the
units of the task's cost (the critic's view is multiplied back by the recorded cost scaling; for a
reward objective both are the negated return, so lower is better on both).

Two indices say whether the views agree:

* the **rank correlation** (Spearman's ρ) of the two surfaces over the grid: does the critic order
  the policies on the plane as their true costs do?
* the **gradient cosine** at a checkpoint, between the critic's actor gradient and the true cost's
  gradient, in the span of the plane's two directions and :data:`RANDOM_DIRECTIONS` random ones
  (orthonormalised). The critic's gradient is the deterministic policy gradient the critic implies,
  Σ_t γ^t ∇_w Ĵ(x_t, π_w(x_t)) over the states x_t the checkpoint's own flights visit (Silver et al.
  2014: with an exact critic this *is* the true gradient), by autograd in float64; the true one is
  central differences of the flown cost along each direction, in float64, at a step h of
  :data:`FD_STEP` × ‖w‖. The stated error is |cos(h) − cos(2h)|, the change when the step doubles
  (the truncation error of central differences is O(h²)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from analysis.defaults import check_resolution
from analysis.errors import AnalysisError
from analysis.executor import INLINE, Executor
from analysis.grids import Landscape, PlanePoints, grid_spans
from analysis.losses import actor_loss
from analysis.recorded import checkpoints, is_spacecraft, network_of, objective, spread, train_steps
from analysis.rollouts import (
    Flights,
    RecordedEnv,
    fly_gym,
    fly_spacecraft,
    horizon_of,
    recorded_task,
)
from analysis.stats import spearman
from telemetry import Recording

#: Start states of the true-cost flights by default.
DEFAULT_TRUTH_PROBES = 64
#: Actor checkpoints, spread over the run, whose true cost is flown (the truth along the trajectory).
CHECKPOINT_TRUTHS = 32
#: Random directions beside the plane's two in the gradient cosine.
RANDOM_DIRECTIONS = 4
#: The central differences' step, as a fraction of the checkpoint's weight norm.
FD_STEP = 1e-3
#: Grid rows flown at once in the spacecraft (their weights, states and scratch stay well under 100 MB).
FLIGHT_ROWS = 512
#: Environments of one Gymnasium vector environment (grid rows × starts).
GYM_ENVS = 1024


@dataclass
class GradientAgreement:
    """The critic's actor gradient against the true cost's, at one checkpoint, in a subspace."""

    cosine: float  # in the whole subspace (the plane's two directions and the random ones); NaN
    # where either gradient is zero there (an actor saturated everywhere, a true cost flat to the step)
    error: float  # |cosine(h) − cosine(2h)|
    plane_cosine: float  # in the plane's two directions only
    critic: np.ndarray  # (m,) the critic's directional derivatives
    true: np.ndarray  # (m,) the true cost's, by central differences
    step: float  # h


@dataclass
class TruthSurface:
    """The true cost of the policies on an actor landscape's plane, with the critic's view of them on
    the same starts and in the same units."""

    alphas: np.ndarray
    betas: np.ndarray
    truth: np.ndarray  # (A, B) mean true discounted cost-to-go from the starts
    critic: np.ndarray  # (A, B) the critic's view, mean Ĵ(x, π_w(x)) × cost scale, on the same starts
    terminated: np.ndarray  # (A, B) share of the flights that terminated
    checkpoint_truth: np.ndarray  # (C,) the true cost at C of the actor's checkpoints, spread over the run
    checkpoint_steps: np.ndarray  # (C,) their steps
    starts: np.ndarray  # (S, obs) the start states
    start_source: str  # where the starts come from, in words
    horizon: int
    gamma: float
    cost_scale: float
    rank_correlation: float
    rank_p_value: float
    gradient: GradientAgreement | None
    info: dict = field(default_factory=dict)

    @property
    def difference(self) -> np.ndarray:
        """The critic's view minus the truth: where the critic flatters (< 0) or slanders (> 0) a policy."""
        return self.critic - self.truth


@dataclass
class Judge:
    """What the truth of one recording is measured with: the actor, the critic that judges it (one
    checkpoint), the start states and how to fly from them."""

    actor: object
    starts: np.ndarray
    start_source: str
    gamma: float
    horizon: int
    cost_scale: float
    objective: str
    task: object = None  # the spacecraft's AttitudeTask, or None for a Gymnasium env
    env: RecordedEnv | None = None
    seeds: list | None = None
    saturation_threshold: float = 0.99

    @classmethod
    def read(cls, recording: Recording, probes: int, horizon: int | None) -> Judge:
        config = recording.config or {}
        sense = objective(recording)
        actor = network_of(recording, "actor")
        gamma, limit = discount_and_limit(recording)
        if is_spacecraft(recording):
            task = recorded_task(recording)
            train = train_steps(recording)
            rows = spread(len(train), probes)
            starts = np.asarray(train.at("state", rows), np.float64)
            return cls(
                actor, starts, f"{len(starts)} recorded states spread over the run",
                gamma, horizon_of(gamma, limit, horizon),
                float((config.get("agent") or {}).get("cost_scale", 1.0)), sense, task=task,
                saturation_threshold=float(config.get("saturation_threshold", 0.99)),
            )  # fmt: skip
        env = RecordedEnv.of(recording)
        seeds = list(range(probes))
        return cls(
            actor, np.empty((0, 0)), f"{probes} resets of {env.id} (seeds 0-{probes - 1})",
            gamma, horizon_of(gamma, limit, horizon), 1.0, sense, env=env, seeds=seeds,
        )  # fmt: skip

    def fly(self, weights: torch.Tensor, *, visits: bool = False) -> Flights:
        """The true cost of the actor rows ``weights`` from every start."""
        if self.env is None:
            return fly_spacecraft(
                self.actor, weights, self.starts, self.task, gamma=self.gamma, horizon=self.horizon,
                saturation_threshold=self.saturation_threshold, visits=visits,
            )  # fmt: skip
        flights, starts = fly_gym(
            self.actor, weights, self.env, self.seeds, gamma=self.gamma, horizon=self.horizon,
            objective=self.objective, visits=visits,
        )  # fmt: skip
        if not len(self.starts):
            self.starts = starts
        return flights

    def critic_view(self, critic_spec, critic_row: np.ndarray, weights: torch.Tensor) -> np.ndarray:
        """mean_x Ĵ(x, π_w(x)) × cost scale on the starts, for each actor row of ``weights``."""
        dtype = weights.dtype
        states = torch.as_tensor(self.starts, dtype=dtype)
        frozen = torch.as_tensor(critic_row[None], dtype=dtype)
        loss = actor_loss(self.actor, states, critic_spec, frozen, objective=self.objective)
        with torch.no_grad():
            return loss(weights).double().numpy() * self.cost_scale


def discount_and_limit(recording: Recording) -> tuple[float, int]:
    """The recorded γ and the episode's step limit: the spacecraft's task, or the recorded Gymnasium
    environment's (10,000 where it states none)."""
    config = recording.config or {}
    if is_spacecraft(recording):
        gamma = float((config.get("agent") or {}).get("gamma", config.get("gamma", 1.0)))
        return gamma, recorded_task(recording).max_steps
    import gymnasium as gym

    env = RecordedEnv.of(recording)
    limit = env.kwargs.get("max_episode_steps", gym.registry[env.id].max_episode_steps)
    return float(config.get("gamma", 1.0)), int(limit) if limit else 10_000


def truth_landscape(
    recording: Recording,
    actor: Landscape,
    *,
    probes: int = DEFAULT_TRUTH_PROBES,
    horizon: int | None = None,
    critic: str = "critic",
    critic_output: int = 0,
    stride: int = 1,
    along: tuple[np.ndarray, np.ndarray] | None = None,
    progress=None,
    executor: Executor | None = None,
) -> TruthSurface:
    """The true-cost surface on the plane and grid of the actor landscape ``actor`` (``stride``: on
    every stride-th point of each axis, the origin included), with the critic's view on the same
    starts, their rank correlation and the gradient cosine at the final checkpoint. ``progress``:
    called with the number of grid points flown; ``executor``: where the grid's flights run, in spans
    of whole chunks (:func:`fly_span`; the values are the same to the bit)."""
    judge = Judge.read(recording, probes, horizon)
    critic_ckpt = checkpoints(recording, critic, critic_output)
    actor_ckpt = checkpoints(recording, "actor")
    plane = actor.plane
    alphas, betas = (strided(axis, stride) for axis in (actor.alphas, actor.betas))
    aa, bb = np.meshgrid(alphas, betas, indexing="ij")
    coords = torch.as_tensor(np.stack([aa.ravel(), bb.ravel()], axis=1), dtype=torch.float64)
    points = PlanePoints(coords, torch.as_tensor(plane.origin, dtype=torch.float64),
                         torch.as_tensor(plane.directions, dtype=torch.float64))  # fmt: skip
    n = aa.size
    rows = FLIGHT_ROWS if judge.env is None else max(1, GYM_ENVS // probes)
    executor = executor or INLINE
    spans = executor.map(fly_span, (judge, points, rows), grid_spans(n, rows, executor.parts))
    truth, ended = (np.concatenate([span[k] for span in spans]) for k in (0, 1))
    if progress is not None:
        progress(n)
    if not len(judge.starts):  # a Gymnasium env's resets, as the flights saw them
        judge.starts = spans[0][2]
    view = np.concatenate([
        judge.critic_view(critic_ckpt.spec, critic_ckpt.weights[-1], points(a, min(n, a + rows)))
        for a in range(0, n, rows)
    ])  # fmt: skip
    along_run = spread(len(actor_ckpt.steps), CHECKPOINT_TRUTHS)
    ckpt_truth = judge.fly(torch.as_tensor(actor_ckpt.weights[along_run])).cost.mean(axis=1)
    finite = np.isfinite(truth) & np.isfinite(view)
    rho, p = spearman(view[finite], truth[finite]) if finite.sum() >= 3 else (float("nan"), float("nan"))
    gradient = gradient_agreement(judge, actor_ckpt.weights[-1], critic_ckpt.spec, critic_ckpt.weights[-1],
                                  plane.directions)  # fmt: skip
    info = {"objective": judge.objective, "critic": critic, "critic_step": int(critic_ckpt.steps[-1])}
    if along is not None:
        info["along"] = _along(judge, truth, points, n, rows, actor_ckpt, critic_ckpt, plane, *along)
    return TruthSurface(
        alphas=alphas,
        betas=betas,
        truth=truth.reshape(aa.shape),
        critic=view.reshape(aa.shape),
        terminated=ended.reshape(aa.shape),
        checkpoint_truth=ckpt_truth,
        checkpoint_steps=actor_ckpt.steps[along_run],
        starts=judge.starts,
        start_source=judge.start_source,
        horizon=judge.horizon,
        gamma=judge.gamma,
        cost_scale=judge.cost_scale,
        rank_correlation=rho,
        rank_p_value=p,
        gradient=gradient,
        info=info,
    )


def fly_span(judge: Judge, points: PlanePoints, rows: int, start: int, stop: int):
    """The grid rows [``start``, ``stop``) flown in chunks of ``rows`` (here, or as one task of an
    executor): their mean truth, their share of terminated flights, and the starts flown from."""
    truth, ended = [], []
    for a in range(start, stop, rows):
        flights = judge.fly(points(a, min(stop, a + rows)))
        truth.append(flights.cost.mean(axis=1))
        ended.append(flights.terminated.mean(axis=1))
    return np.concatenate(truth), np.concatenate(ended), judge.starts


def _along(judge, truth, points, n, rows, actor_ckpt, critic_ckpt, plane, steps, judge_steps) -> dict:
    """The indices along training: at each actor checkpoint ``steps[k]`` judged by the critic of
    ``judge_steps[k]``, the rank correlation of that critic's view of the plane with the truth (which
    does not depend on the critic) and the gradient cosine there."""
    actor_at = {int(s): i for i, s in enumerate(actor_ckpt.steps)}
    critic_at = {int(s): i for i, s in enumerate(critic_ckpt.steps)}
    out = {name: np.full(len(steps), np.nan) for name in ("rank_correlation", "cosine", "cosine_error")}
    finite = np.isfinite(truth)
    for k, (step, judged) in enumerate(zip(steps, judge_steps)):
        critic_row = critic_ckpt.weights[critic_at[int(judged)]]
        view = np.concatenate([judge.critic_view(critic_ckpt.spec, critic_row, points(a, min(n, a + rows)))
                               for a in range(0, n, rows)])  # fmt: skip
        ok = finite & np.isfinite(view)
        if ok.sum() >= 3:
            out["rank_correlation"][k] = spearman(view[ok], truth[ok])[0]
        actor_row = actor_ckpt.weights[actor_at[int(step)]]
        g = gradient_agreement(judge, actor_row, critic_ckpt.spec, critic_row, plane.directions)
        out["cosine"][k], out["cosine_error"][k] = g.cosine, g.error
    return {"steps": np.asarray(steps, np.int64), "judge_steps": np.asarray(judge_steps, np.int64), **out}


def strided(axis: np.ndarray, stride: int) -> np.ndarray:
    """Every ``stride``-th point of an odd grid axis, symmetric about its centre (which it keeps)."""
    centre = len(axis) // 2
    if stride < 1 or centre % stride:
        raise AnalysisError(
            f"a truth stride of {stride} does not divide the grid's half-width {centre} "
            f"({len(axis)} grid points)"
        )
    return axis[centre % stride :: stride]


def coarse_stride(axes: tuple[int, int], points: int = 11) -> int:
    """The largest stride that leaves at least ``points`` points on both grid axes of ``axes`` points
    (:func:`strided`), e.g. 5 for 51 × 51, 3 for 31 × 31: a study's truth on a coarser grid."""
    halves, want = [n // 2 for n in axes], max(1, (points - 1) // 2)
    fits = [d for d in range(1, min(halves) + 1) if all(h % d == 0 and h // d >= want for h in halves)]
    return max(fits or [1])


def subspace(directions: np.ndarray, dim: int, seed: int = 0) -> np.ndarray:
    """Orthonormal rows spanning the plane's ``directions`` (2, D) and :data:`RANDOM_DIRECTIONS`
    Gaussian ones (seeded): the plane's span first."""
    rng = np.random.default_rng(seed)
    rows = np.concatenate([np.asarray(directions, np.float64), rng.standard_normal((RANDOM_DIRECTIONS, dim))])
    q, _ = np.linalg.qr(rows.T)
    return q.T


def gradient_agreement(
    judge: Judge, actor_row: np.ndarray, critic_spec, critic_row: np.ndarray, directions: np.ndarray
) -> GradientAgreement:
    """The cosine between the critic's deterministic policy gradient and the true cost's gradient at
    the actor weights ``actor_row``, judged by the critic weights ``critic_row`` (module docstring)."""
    w0 = np.asarray(actor_row, np.float64)
    basis = subspace(directions, len(w0))
    h = FD_STEP * max(float(np.linalg.norm(w0)), 1e-6)
    # the critic's: the discounted states the checkpoint's own flights visit
    flights = judge.fly(torch.as_tensor(w0[None]), visits=True)
    states = np.concatenate([s for s, _ in flights.visited])
    discounts = np.concatenate([d for _, d in flights.visited])
    keep = discounts > 0
    weights = torch.as_tensor(w0[None], dtype=torch.float64).requires_grad_(True)
    frozen = torch.as_tensor(critic_row[None], dtype=torch.float64)
    x = torch.as_tensor(states[keep], dtype=torch.float64)
    action = judge.actor.forward(weights, x)  # (1, T, act)
    z = torch.cat([x[None], action], dim=-1)
    values = critic_spec.forward(frozen, z[0])[0, :, 0]
    sign = -1.0 if judge.objective == "reward" else 1.0
    total = sign * (torch.as_tensor(discounts[keep]) * values).sum() / len(judge.starts) * judge.cost_scale
    (grad,) = torch.autograd.grad(total, weights)
    critic_dirs = basis @ grad[0].numpy()

    def true_dirs(step: float) -> np.ndarray:
        rows = np.concatenate([w0 + step * basis, w0 - step * basis])
        cost = judge.fly(torch.as_tensor(rows)).cost.mean(axis=1)
        m = len(basis)
        return (cost[:m] - cost[m:]) / (2 * step)

    true_h, true_2h = true_dirs(h), true_dirs(2 * h)

    def cosine(a: np.ndarray, b: np.ndarray) -> float:
        norm = float(np.linalg.norm(a) * np.linalg.norm(b))
        return float(a @ b / norm) if norm > 0 else float("nan")

    cos_h = cosine(critic_dirs, true_h)  # NaN where a gradient is zero (e.g. a saturated actor's)
    return GradientAgreement(
        cosine=cos_h,
        error=abs(cos_h - cosine(critic_dirs, true_2h)),
        plane_cosine=cosine(critic_dirs[:2], true_h[:2]),
        critic=critic_dirs,
        true=true_h,
        step=h,
    )


def truth_work(recording: Recording, options, actor_net, critic_net) -> float:
    """The floating-point operations of :func:`truth_landscape` with ``options`` (an
    :class:`analysis.run.AnalysisOptions`): the actor on every start's state at every flight step of
    every grid point, checkpoint and gradient direction, and the critic's view of every grid point."""
    steps = horizon_of(*discount_and_limit(recording), options.truth_horizon)
    rows, cols = (
        len(strided(np.zeros(n), options.truth_stride)) for n in check_resolution(options.resolution)
    )
    flights = rows * cols + CHECKPOINT_TRUTHS + 4 * (2 + RANDOM_DIRECTIONS)
    per_start = steps * actor_net.flops_per_sample
    view = rows * cols * (actor_net.flops_per_sample + critic_net.flops_per_sample)
    return float(options.truth_probes * (flights * per_start + view))
