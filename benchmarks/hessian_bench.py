"""The Hessian's top 5, λ_min and trace of the paper's critic loss, three ways, in one invocation.

The loss: the critic match loss mean_t (J(x_t, u_t; w) − y_t)² of the paper's critic (64 × 64 tanh,
4,929 weights) at the final checkpoint of a ``target`` run trained here (by default at the study's
protocol, 100 episodes × 5000 steps), over 512 of its recorded samples: what ``landscape analyze
--hessian`` differentiates.

1. ``analysis.hessian.curvature`` as it is: products written out layer by layer for a block of
   directions (:mod:`analysis.mlp_hessian`), both ends from one block-Lanczos space, the trace exact
   (the Hessian's diagonal carried down the layers); float64, Ritz residuals ≤ 1e-10 |θ|.
2. The previous algorithm, kept here as the baseline: one autograd double-backward product at a
   time (``HessianOperator``), ARPACK for the top 5 and again (shifted) for λ_min, then 64 probes
   one by one; same float64, same tolerance.
3. PyHessian 0.1 (``pip install pyhessian==0.1``; skipped if absent) on the same loss in float32 as
   it runs: ``eigenvalues(top_n=5)`` (power iteration with deflation, stopping at a relative change
   of 1e-3) and ``trace()`` (Hutchinson until the mean changes by < 1e-3). Its "top" eigenvalues
   are the largest in magnitude: for an indefinite Hessian they are not the top algebraic ones.

The three run interleaved, ``--repeat`` times (this machine's speed drifts); medians and best of each
are printed with the ratios, the products each took and how far each answer is from the exact one.

Run: python benchmarks/hessian_bench.py [--repeat N] [--samples S] [--episodes E] [--steps T]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from analysis.grids import LossData, critic_weight_loss
from analysis.hessian import HessianOperator, OneRow, curvature, extreme_eigenpairs, hessian_operator
from analysis.recorded import checkpoints, spread, train_steps
from landscape.cli import main as landscape
from telemetry import open_recording

K, PROBES = 5, 64


def train_run(folder: Path, episodes: int, steps: int) -> Path:
    """A ``target`` run with the paper's networks (a real critic and its recorded samples)."""
    size = ["--episodes", str(episodes), "--steps", str(steps)]
    code = landscape(
        ["train", "--variant", "target", *size, "--out", str(folder), "--no-rrd", "--no-progress", "--force"]
    )
    assert code in (0, None), code
    return folder / "target-seed0.mcap"


def losses(path: Path, samples: int) -> tuple[OneRow, OneRow, np.ndarray]:
    """The match loss in float64 (ours) and float32 (PyHessian's default), and the final checkpoint."""
    with open_recording(path) as rec:
        ckpt, train = checkpoints(rec, "critic"), train_steps(rec)
        rows = spread(len(train["step"]), samples)
        made = [
            OneRow(
                critic_weight_loss(
                    LossData(rec, ckpt, train, rows, torch.device("cpu"), "paper", None, dtype)
                )
            )
            for dtype in (torch.float64, torch.float32)
        ]
    return made[0], made[1], ckpt.weights[-1].astype(np.float64)


def previous(f: OneRow, w0: np.ndarray) -> dict:
    """The previous algorithm: ARPACK twice on one double-backward product at a time, then 64 probes."""
    op = HessianOperator(f, w0)
    values, _ = extreme_eigenpairs(op, K, "LA")
    low, _ = extreme_eigenpairs(op, 1, "SA", top=float(values[0]))
    rng = np.random.default_rng(0)
    quads = []
    for _ in range(PROBES):
        z = rng.integers(0, 2, size=len(w0)).astype(np.float64) * 2.0 - 1.0
        quads.append(z @ (op @ z))
    trace = f"{np.mean(quads):.2f} ± {np.std(quads, ddof=1) / np.sqrt(PROBES):.2f}"
    return {"top": values, "min": float(low[0]), "trace": trace, "products": op.products}


def current(f: OneRow, w0: np.ndarray) -> dict:
    c = curvature(f, w0, K, trace_probes=PROBES)
    trace = f"{c.trace:.2f} (exact)" if c.trace_stderr == 0 else f"{c.trace:.2f} ± {c.trace_stderr:.2f}"
    return {"top": c.eigenvalues, "min": c.lambda_min, "trace": trace, "products": c.products}


class _Weights(torch.nn.Module):
    """The loss as PyHessian wants it: a model whose one parameter is the flat weight vector, its
    ``forward`` the loss itself (the criterion passes it through)."""

    def __init__(self, f: OneRow, w0: np.ndarray) -> None:
        super().__init__()
        self.f, self.w = f, torch.nn.Parameter(torch.tensor(w0, dtype=torch.float32))

    def forward(self, _inputs):
        return self.f(self.w)


def pyhessian(f32: OneRow, w0: np.ndarray) -> dict | None:
    try:
        import pyhessian  # noqa: F401 (its package attribute ``hessian`` is the class, not the module)
    except ImportError:
        return None
    module = sys.modules["pyhessian.hessian"]
    torch.manual_seed(0)
    h = module.hessian(
        _Weights(f32, w0), lambda loss, _t: loss, data=(torch.zeros(1), torch.zeros(1)), cuda=False
    )
    count, product = [0], module.hessian_vector_product

    def counted(*args, **kwargs):
        count[0] += 1
        return product(*args, **kwargs)

    module.hessian_vector_product = counted
    try:
        values, _ = h.eigenvalues(top_n=K)
        trace = float(np.mean(h.trace()))
    finally:
        module.hessian_vector_product = product
    return {"top": np.array(values), "min": float("nan"), "trace": f"{trace:.2f}", "products": count[0]}


def timed(fn, *args) -> tuple[float, dict | None]:
    start = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - start, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--samples", type=int, default=512)
    parser.add_argument("--episodes", type=int, default=100, help="of the target run (default 100)")
    parser.add_argument("--steps", type=int, default=5000, help="per episode (default 5000)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="hessian-bench-") as folder:
        f64, f32, w0 = losses(train_run(Path(folder), args.episodes, args.steps), args.samples)
    threads = torch.get_num_threads()
    print(f"critic match loss: {len(w0)} weights, {args.samples} samples, torch threads {threads}")
    op = hessian_operator(f64, w0)
    print(f"current products: {type(getattr(op, 'op', op)).__name__}")
    runs = {"current": current, "previous": previous, "pyhessian": pyhessian}
    times: dict[str, list[float]] = {name: [] for name in runs}
    answers: dict[str, dict | None] = {}
    for _ in range(args.repeat):
        for name, fn in runs.items():
            seconds, out = timed(fn, f32 if name == "pyhessian" else f64, w0)
            if out is not None:
                times[name].append(seconds)
            answers[name] = out
    exact = answers["previous"]
    scale = float(np.abs(exact["top"]).max())
    print(f"exact (the previous algorithm's): top {np.array2string(exact['top'], precision=6)}, "
          f"λ_min {exact['min']:.6f}, trace {exact['trace']}")  # fmt: skip
    for name in runs:
        out = answers[name]
        if out is None:
            print(f"{name:10s} not installed (pip install pyhessian==0.1)")
            continue
        top_err = np.abs(np.sort(out["top"])[::-1] - exact["top"]).max() / scale
        min_err = abs(out["min"] - exact["min"]) / scale if np.isfinite(out["min"]) else float("nan")
        top = np.array2string(out["top"], precision=2)
        print(f"{name:10s} median {statistics.median(times[name]):.3f} s, best {min(times[name]):.3f} s, "
              f"{out['products']} products; top-5 error {top_err:.1e}, λ_min error {min_err:.1e} "
              f"(relative to λ_max), trace {out['trace']}; top {top}")  # fmt: skip
    now, before = statistics.median(times["current"]), statistics.median(times["previous"])
    best = min(times["previous"]) / min(times["current"])
    print(f"current vs previous: {before / now:.2f}x faster (median; best {best:.2f}x)")
    if times["pyhessian"]:
        ph = statistics.median(times["pyhessian"])
        print(f"current / PyHessian top-5 + trace: {now / ph:.2f}x its time (target ≤ 2x)")


if __name__ == "__main__":
    main()
