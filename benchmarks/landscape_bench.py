"""Loss-grid speed against this machine's arithmetic roofline, measured in the same run.

0. Prints the rate of the grids' tanh (numba's tanh32 on every thread, ``analysis.networks.tanh_``)
   beside torch's own float32 tanh on this machine, which is 2-15x slower on AVX2-only CPUs.
1. Measures batched-matmul throughput (FLOP/s) at the grid's own layer shapes and tanh throughput
   (elements/s) with torch on this machine: the best over several chunk sizes, outputs preallocated,
   interleaved with the grid timings (best of five each), since this machine's speed drifts. The
   roofline's tanh rate is the faster of torch's and the grid's own path (0.).
2. Derives the roofline time of a critic-match-loss grid: per (grid point, sample) the critic does
   2·(10·64 + 64·64 + 64·1) FLOPs of matmul and 128 tanh.
3. Times ``analysis.critic_landscape`` at the default settings (51×51 grid, 2048 samples) on a
   synthetic recording and prints the achieved fraction of the roofline (target >= 60 %), beside
   a Li-style per-point loop and the loss-landscapes package (``pip install loss-landscapes==3.0.6``;
   ``random_plane`` with a ``Loss`` metric, the same 51 × 51 × 2048 evaluations of the same critic
   as a module), all interleaved.
4. Times the whole ``landscape analyze`` of a recording shaped like a paper run (1,100 checkpoints
   of critic and actor, 500k steps) — target under a minute.
5. The generic (program) path on the paper's critic: ``agents.networks.Critic(64, 0.5)``
   exported with :func:`analysis.programs.export_program`, evaluated through
   :class:`analysis.networks.ProgramNetwork` + ``critic_match_loss`` on the same plane, grid (51×51)
   and 2048 samples as the MLP fast path of 3., interleaved with it (best of five each). Prints the
   time ratio program / MLP (target: within 1.5×) and checks both give the same grid.
6. CleanRL's TD3 critic (two inputs, 256-unit ReLU: Linear(obs+act, 256), ReLU,
   Linear(256, 256), ReLU, Linear(256, 1), Pendulum sizes obs 3, act 1): the generic path's grid
   against a Li-style per-point loop (for each grid point: ``vector_to_parameters`` into the module,
   all samples in one batch under ``no_grad``, next point) on the same filter-normalised random
   plane, grid points and synthetic Pendulum-like samples, interleaved (best of five each). Prints
   both times and the ratio (target: the generic path is not slower). The grid is smaller than the
   paper critic's (21×21 × 2048 by default, ``--td3-res``/``--td3-samples``) so the loop stays short.

Run: python benchmarks/landscape_bench.py [--quick] [--repeat N] [--td3-res R] [--td3-samples S]
(``--quick``: a 50k-step run, best of two, an 11×11 grid for 6.; for trying the script, not for figures)
"""

from __future__ import annotations

import argparse
import copy
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agents.networks import Critic, layout, num_params
from analysis import GridOptions, MLPSpec, critic_landscape, critic_match_loss, evaluate_plane, grid_chunk
from analysis.grids import DEFAULT_MARGIN, grid_axes
from analysis.networks import ProgramNetwork
from analysis.planes import random_plane
from analysis.programs import Program, export_program
from analysis.recorded import spread
from analysis.run import AnalysisOptions
from landscape.analyze import analyse_file
from telemetry import FieldSpec, Recorder, open_recording

HIDDEN, INPUTS, SAMPLES, RES = 64, 10, 2048, 51
DT, MAX_TORQUE = 0.01, 0.5  # the paper's time step (s) and torque limit (N·m)
EPISODE_STEPS = 5000  # steps per synthetic episode
BLOCK = 5000  # steps recorded per call
RUN_STEPS, RUN_CHECKPOINTS = 500_000, 1_100  # a paper-shaped run
TD3_OBS, TD3_ACT, TD3_HIDDEN = 3, 1, 256  # CleanRL's TD3 critic at Pendulum-v1's sizes
TD3_RES, TD3_SAMPLES = 21, 2048  # its grid: small enough that the per-point loop stays short
TIMELINE = 20  # landscapes along training in the long analyze


def best(fn, repeat=5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def machine_rates(chunk: int) -> tuple[float, float]:
    """Best-case rates: outputs into preallocated tensors, so no allocation is charged to the machine."""
    g = torch.randn(chunk, SAMPLES, HIDDEN)
    w = torch.randn(chunk, HIDDEN, HIDDEN)
    b = torch.randn(chunk, 1, HIDDEN)
    out = torch.empty(chunk, SAMPLES, HIDDEN)
    t = best(lambda: torch.baddbmm(b, g, w, out=out))
    flops = 2 * chunk * SAMPLES * HIDDEN * HIDDEN / t
    t = best(lambda: torch.tanh(g, out=out))
    return flops, g.numel() / t


def synthetic_run(path: Path, steps: int, checkpoints: int) -> None:
    rng = np.random.default_rng(0)
    config = {"task": {"dt": DT, "max_torque": MAX_TORQUE}}
    rec = Recorder(path, config=config, weights_every=max(1, steps // checkpoints))
    rec.add_step_stream(
        "train",
        [
            FieldSpec("state", (7,)),
            FieldSpec("action", (3,)),
            FieldSpec("td_target"),
            FieldSpec("td_error"),
            FieldSpec("attitude_error"),
            FieldSpec("terminal", (), "bool"),
        ],
    )
    rec.add_step_stream(
        "episodes",
        [
            FieldSpec("mean_td"),
            FieldSpec("std_td"),
            FieldSpec("mean_abs_td"),
            FieldSpec("terminated", (), "bool"),
            FieldSpec("saturation_fraction"),
            FieldSpec("final_attitude_error"),
        ],
    )
    for name in ("actor", "critic"):
        rec.add_vector_stream(name, num_params(name, HIDDEN), layout(name, HIDDEN, MAX_TORQUE))
    rec.start()
    walk = {
        n: rng.normal(scale=0.1, size=num_params(n, HIDDEN)).astype(np.float32) for n in ("actor", "critic")
    }
    for start in range(0, steps, BLOCK):
        n = min(BLOCK, steps - start)
        s = np.arange(start, start + n)
        ep = s // EPISODE_STEPS
        vals = {
            "state": rng.normal(size=(n, 7)),
            "action": rng.uniform(-MAX_TORQUE, MAX_TORQUE, (n, 3)),
            "td_target": rng.normal(size=n),
            "td_error": rng.normal(size=n),
            "attitude_error": rng.random(n),
            "terminal": np.zeros(n, bool),
        }
        rec.record_steps("train", s, ep, (s % EPISODE_STEPS) * DT, np.full(n, rec.now_ns()), vals)
        rec.record_step(
            "episodes",
            int(s[-1]),
            int(ep[-1]),
            EPISODE_STEPS * DT,
            mean_td=0.1,
            std_td=0.2,
            mean_abs_td=0.3,
            terminated=False,
            saturation_fraction=0.5,
            final_attitude_error=0.1,
        )
        for c in range(0, n, max(1, steps // checkpoints)):
            for name, w in walk.items():
                w += rng.normal(scale=0.01, size=w.size).astype(np.float32) * (1 + start / steps)
                rec.record_vector(name, int(s[c]), int(ep[c]), 0.0, w)
    rec.close()


class CleanRLQNetwork(nn.Module):
    """CleanRL's TD3 critic (``td3_continuous_action.py``): Q(s, a) of the two inputs side by side."""

    def __init__(self, obs_dim: int = TD3_OBS, act_dim: int = TD3_ACT) -> None:
        super().__init__()
        self.fc1 = nn.Linear(obs_dim + act_dim, TD3_HIDDEN)
        self.fc2 = nn.Linear(TD3_HIDDEN, TD3_HIDDEN)
        self.fc3 = nn.Linear(TD3_HIDDEN, 1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x, a], 1)
        x = torch.relu(self.fc1(x))
        x = torch.relu(self.fc2(x))
        return self.fc3(x)


def program_network(module: nn.Module, example_inputs: tuple[torch.Tensor, ...], name: str) -> ProgramNetwork:
    """``module`` as the analyzer sees a user's network: exported, through JSON, loaded back."""
    return ProgramNetwork(Program.from_json(export_program(module, example_inputs, name=name), source=name))


def pendulum_samples(n: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthetic Pendulum-v1 transitions: inputs (n, 4) = (cos θ, sin θ, θ̇, torque), TD targets (n,)."""
    theta = rng.uniform(-np.pi, np.pi, n)
    inputs = np.stack([np.cos(theta), np.sin(theta), rng.uniform(-8, 8, n), rng.uniform(-2, 2, n)], 1)
    targets = rng.uniform(-16.3, 0.0, n)  # a Pendulum reward's range
    return torch.as_tensor(inputs, dtype=torch.float32), torch.as_tensor(targets, dtype=torch.float32)


def per_point_loop(module: nn.Module, plane, alphas, betas, obs, act, targets) -> np.ndarray:
    """Li et al.'s loop: for each grid point, the point's weights into ``module`` (``vector_to_parameters``),
    every sample in one batch under ``no_grad``, the loss, the next point. The points are built as
    :func:`analysis.evaluate_plane` builds them (origin + α δ + β η in float64, then float32)."""
    origin = torch.as_tensor(plane.origin, dtype=torch.float64)
    dirs = torch.as_tensor(plane.directions, dtype=torch.float64)
    values = np.empty((len(alphas), len(betas)))
    with torch.no_grad():
        for i, a in enumerate(alphas):
            for j, b in enumerate(betas):
                point = torch.addmm(origin[None], torch.tensor([[a, b]], dtype=torch.float64), dirs)[0]
                torch.nn.utils.vector_to_parameters(point.float(), module.parameters())
                q = module(obs, act).view(-1)
                values[i, j] = (q - targets).square().mean().item()
    return values


def timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


class _JoinedCritic(torch.nn.Module):
    """The paper's critic taking (state, action) as one tensor, as loss-landscapes' ``Loss`` calls it."""

    def __init__(self, critic: torch.nn.Module) -> None:
        super().__init__()
        self.critic = critic

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.critic(z[:, :7], z[:, 7:]).reshape(-1)


def loss_landscapes_plane(critic: torch.nn.Module, inputs: torch.Tensor, targets: torch.Tensor):
    """The loss-landscapes package's own grid of the same size (``random_plane`` with a ``Loss``
    metric, its recommended filter normalisation), as a thunk; None where it is not installed."""
    try:
        import loss_landscapes
        import loss_landscapes.metrics
    except ImportError:
        return None
    model = _JoinedCritic(copy.deepcopy(critic))
    metric = loss_landscapes.metrics.Loss(torch.nn.functional.mse_loss, inputs, targets)

    def plane():
        with torch.no_grad():
            return loss_landscapes.random_plane(
                model, metric, distance=1.0, steps=RES, normalization="filter"
            )

    return plane


def relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def td3_critic_bench(res: int, samples: int, repeat: int) -> None:
    """6.: CleanRL's 256-unit TD3 critic, the generic path's grid vs a Li-style per-point loop."""
    torch.manual_seed(0)
    qf = CleanRLQNetwork()
    net = program_network(qf, (torch.zeros(1, TD3_OBS), torch.zeros(1, TD3_ACT)), "qf1")
    reference = torch.nn.utils.parameters_to_vector(qf.parameters()).detach().numpy()
    plane = random_plane(reference, net, seed=0)  # filter-normalised (Li et al.), origin = the critic
    alphas, betas = grid_axes(np.zeros((0, 2)), res, DEFAULT_MARGIN)
    inputs, targets = pendulum_samples(samples, np.random.default_rng(1))
    obs, act = inputs[:, :TD3_OBS], inputs[:, TD3_OBS:]
    loss = critic_match_loss(net, inputs, targets)
    probe = copy.deepcopy(qf)  # the loop's module, whose parameters it overwrites

    def generic():
        return evaluate_plane(plane, alphas, betas, loss, device=torch.device("cpu"))

    def loop():
        return per_point_loop(probe, plane, alphas, betas, obs, act, targets)

    small = grid_axes(np.zeros((0, 2)), 3, DEFAULT_MARGIN)
    evaluate_plane(plane, *small, loss, device=torch.device("cpu"))  # warm-up
    per_point_loop(probe, plane, *small, obs, act, targets)
    generic_s = loop_s = math.inf
    for _ in range(repeat):  # interleaved, best of each
        t, grid_values = timed(generic)
        generic_s = min(generic_s, t)
        t, loop_values = timed(loop)
        loop_s = min(loop_s, t)
    diff = relative_difference(grid_values, loop_values)
    assert diff < 1e-4, diff
    points = res * res
    print(
        f"CleanRL TD3 critic (Linear({TD3_OBS}+{TD3_ACT}, {TD3_HIDDEN}), ReLU, Linear({TD3_HIDDEN}, "
        f"{TD3_HIDDEN}), ReLU, Linear({TD3_HIDDEN}, 1); {net.num_params:,} weights), grid {res}x{res} x "
        f"{samples} samples (smaller than the paper critic's so the per-point loop stays short), "
        f"best of {repeat} interleaved:"
    )
    print(
        f"  generic program path {generic_s:.2f} s ({generic_s / points * 1e3:.2f} ms/point, "
        f"{grid_chunk(loss.point_bytes)} points per call), Li-style per-point loop {loop_s:.2f} s "
        f"({loop_s / points * 1e3:.2f} ms/point): generic / loop = {generic_s / loop_s:.2f}x "
        f"(target <= 1.00x); grids agree to {diff:.1e} (relative)"
    )


def tanh_rates(n: int = 1 << 24, repeat: int = 3) -> tuple[float, float]:
    """Elements/s of the grid's tanh path (``analysis.networks.tanh_``: numba's tanh32 on every
    thread) and of torch's own ``tanh_`` on a float32 CPU tensor of ``n`` elements (best of
    ``repeat``, interleaved)."""
    from analysis.networks import tanh_

    x = torch.randn(n) * 2
    ours, torchs = [], []
    tanh_(x.clone())  # compiled (or loaded) before timing
    for _ in range(repeat):
        for fn, times in ((tanh_, ours), (torch.Tensor.tanh_, torchs)):
            y = x.clone()
            t0 = time.perf_counter()
            fn(y)
            times.append(time.perf_counter() - t0)
    return n / min(ours), n / min(torchs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small run to try the script (no figures)")
    parser.add_argument("--repeat", type=int, default=None, help="interleaved rounds, best of (default 5)")
    parser.add_argument("--td3-res", type=int, default=None, help=f"TD3 critic grid size (default {TD3_RES})")
    parser.add_argument("--td3-samples", type=int, default=TD3_SAMPLES, help="TD3 critic samples")
    args = parser.parse_args()
    repeat = args.repeat or (2 if args.quick else 5)
    td3_res = args.td3_res or (11 if args.quick else TD3_RES)
    run_steps, run_checkpoints = (50_000, 110) if args.quick else (RUN_STEPS, RUN_CHECKPOINTS)
    started = time.perf_counter()
    torch.set_num_threads(2)
    ours, torchs = tanh_rates()
    print(
        f"tanh of the grids: numba tanh32 (the path used) {ours / 1e9:.2f} G/s, "
        f"torch tanh_ {torchs / 1e9:.2f} G/s on this machine ({ours / torchs:.1f}x)"
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = tmp / "paper-shaped.mcap"
        synthetic_run(run, run_steps, run_checkpoints)
        with open_recording(run) as rec:
            critic_landscape(rec, GridOptions(resolution=5), samples=64)  # warm-up
            land = critic_landscape(rec, GridOptions(resolution=RES), samples=SAMPLES)
            # time the grid alone (the same call the analyzer makes), without PCA and checkpoint losses
            train = rec.scalars("train")
            idx = spread(len(train["step"]), SAMPLES)
            inputs = torch.as_tensor(
                np.concatenate([train["state"][idx], train["action"][idx]], 1), dtype=torch.float32
            )
            targets = torch.as_tensor(train["td_target"][idx], dtype=torch.float32)
            loss = critic_match_loss(MLPSpec.from_layout(rec.layouts["critic"]), inputs, targets)
            # the generic path on the same network: the paper's critic as a user's module, exported
            paper_critic = Critic(HIDDEN, MAX_TORQUE)
            net = program_network(paper_critic, (torch.zeros(1, 7), torch.zeros(1, 3)), "critic")
            program_loss = critic_match_loss(net, inputs, targets)

            def grid(which=loss):
                return evaluate_plane(land.plane, land.alphas, land.betas, which, device=torch.device("cpu"))

            grid(program_loss)  # warm-up of the generic path
            # the same chunk of grid points per batched call as the analyzer (its default memory budget)
            chunk = grid_chunk(loss.point_bytes)
            # Li et al.'s loop on the paper's critic as a module, with the recorded critic's layout
            module = Critic(HIDDEN, MAX_TORQUE)
            obs, act = inputs[:, :7], inputs[:, 7:]

            def loop():
                return per_point_loop(module, land.plane, land.alphas, land.betas, obs, act, targets)

            def with_algebra():  # the batched grid with the plane's algebra (analysis.fastgrid)
                return evaluate_plane(land.plane, land.alphas, land.betas, loss, device=torch.device("cpu"),
                                      algebra=True)  # fmt: skip

            package = loss_landscapes_plane(module, inputs, targets)

            # interleaved, best of each: this machine's speed drifts by tens of percent within a minute
            grid_s = program_s = loop_s = algebra_s = package_s = math.inf
            flops, tanhs = 0.0, 0.0
            for _ in range(repeat):
                t, mlp_values = timed(grid)
                grid_s = min(grid_s, t)
                t, loop_values = timed(loop)
                loop_s = min(loop_s, t)
                t, algebra_values = timed(with_algebra)
                algebra_s = min(algebra_s, t)
                t, program_values = timed(lambda: grid(program_loss))
                program_s = min(program_s, t)
                if package is not None:
                    package_s = min(package_s, timed(package)[0])
                # the machine's best over chunk sizes, so a cache-friendlier chunk would not beat the roofline
                for c in sorted({1, 4, 8, 16, chunk}):
                    f, t = machine_rates(c)
                    flops, tanhs = max(flops, f), max(tanhs, t)
        evals = RES * RES * SAMPLES
        # per (grid point, sample) after the plane's algebra: the first layer is two multiply-adds per
        # unit (P0 + α Pδ + β Pη), the second a 64x64 matrix product, the output a dot product; 2·64 tanh
        algebra_flops = 2 * 2 * HIDDEN + 2 * (HIDDEN * HIDDEN + HIDDEN)
        plain_flops = 2 * (INPUTS * HIDDEN + HIDDEN * HIDDEN + HIDDEN)
        tanhs = max(tanhs, ours)  # the grid's own tanh path, where it beats torch's
        roof = evals * algebra_flops / flops + evals * 2 * HIDDEN / tanhs
        plain_roof = evals * plain_flops / flops + evals * 2 * HIDDEN / tanhs
        print(
            f"machine, best at the grid's layer shapes (1-{chunk} grid points x {SAMPLES} samples per call, "
            f"2 threads): batched matmul {flops / 1e9:.1f} GFLOP/s, tanh {tanhs / 1e6:.0f} M/s"
        )
        print(
            f"grid {RES}x{RES} x {SAMPLES} samples = {evals / 1e6:.1f} M critic evaluations, best of "
            f"{repeat} interleaved: analyzer {grid_s:.2f} s ({evals / grid_s / 1e6:.2f} M evals/s); "
            f"with the plane's algebra {algebra_s:.2f} s ({evals / algebra_s / 1e6:.2f} M/s); Li-style "
            f"per-point loop {loop_s:.2f} s ({evals / loop_s / 1e6:.2f} M/s)"
        )
        print(
            f"  analyzer vs the per-point loop: {loop_s / grid_s:.2f}x faster (target >= 4x); "
            f"the algebra vs the analyzer's default: {grid_s / algebra_s:.2f}x"
        )
        if package is None:
            print("  loss-landscapes not installed (pip install loss-landscapes==3.0.6): not compared")
        else:
            print(
                f"  the loss-landscapes package (random_plane, steps={RES}, filter-normalised, a Loss "
                f"metric over the same {SAMPLES} samples, the same critic as a module) {package_s:.2f} s: "
                f"the analyzer is {package_s / grid_s:.2f}x faster"
            )
        print(
            f"  roofline ({plain_flops:,} FLOP + {2 * HIDDEN} tanh per evaluation) {plain_roof:.2f} s -> "
            f"achieved {plain_roof / grid_s:.0%} of it (target >= 60%); after the algebra "
            f"({algebra_flops:,} FLOP) {roof:.2f} s, which is {loop_s / roof:.2f}x the per-point loop: the "
            "most any evaluation of these FLOPs at this machine's rates could reach"
        )
        for name, values in (("per-point loop", loop_values), ("grid with the algebra", algebra_values)):
            diff = relative_difference(mlp_values, values)
            assert diff < 1e-4, (name, diff)
            print(f"  the analyzer's grid agrees with the {name} to {diff:.1e} (relative)")
        diff = relative_difference(program_values, mlp_values)
        assert diff < 1e-4, diff
        print(
            f"generic program path on the paper's critic (Critic({HIDDEN}, {MAX_TORQUE}) exported, "
            f"ProgramNetwork, {grid_chunk(program_loss.point_bytes)} points per call), same grid and "
            f"samples, best of {repeat} interleaved: {program_s:.2f} s vs MLP fast path {grid_s:.2f} s: "
            f"program / MLP = {program_s / grid_s:.2f}x (target <= 1.5x); "
            f"grids agree to {diff:.1e} (relative)"
        )
        assert np.isfinite(land.values).all()
        td3_critic_bench(td3_res, args.td3_samples, repeat)
        t0 = time.perf_counter()
        analyse_file(run, tmp / "out.rrd")
        print(
            f"landscape analyze of a paper-shaped run ({run_steps:,} steps, "
            f"{run_checkpoints:,} checkpoints): "
            f"{time.perf_counter() - t0:.1f} s (target < 60 s)"
        )
        t0 = time.perf_counter()
        analyse_file(run, tmp / "timeline.rrd", AnalysisOptions(timeline=TIMELINE, hessian=True))
        print(
            f"  the same with --timeline {TIMELINE} --hessian: {time.perf_counter() - t0:.1f} s "
            "(target < 60 s)"
        )
    print(f"whole benchmark: {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
