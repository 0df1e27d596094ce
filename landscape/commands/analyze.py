"""`landscape analyze`: one recording → loss landscapes and trajectories in Rerun, .npz and a report."""

from __future__ import annotations

import argparse
from pathlib import Path

from analysis.budgets import DEFAULT_FLOPS, parse_size
from analysis.defaults import DEFAULT_PROBES, DEFAULT_RESOLUTION, DEFAULT_SAMPLES, DEVICES, check_resolution
from analysis.errors import AnalysisError
from analysis.truth import DEFAULT_TRUTH_PROBES
from landscape.args import UsageError, grid_resolution, positive_int


def resolution_arg(text: str) -> int:
    """argparse type of ``--resolution``: grid points per axis, by the one rule of
    :func:`analysis.grids.check_resolution` (odd, >= 3), as a one-line usage error otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an odd integer, got {text!r}") from None
    try:
        check_resolution(value)
    except AnalysisError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def add_grid_options(p: argparse.ArgumentParser, each: str = "") -> None:
    """``--resolution``, ``--samples``, ``--probes`` and ``--device``: how the landscapes are sampled
    and evaluated (``each``: e.g. " per run")."""
    p.add_argument(
        "--resolution",
        type=resolution_arg,
        default=DEFAULT_RESOLUTION,
        help=f"grid points per axis, odd (default {DEFAULT_RESOLUTION})",
    )
    p.add_argument(
        "--samples",
        type=positive_int,
        default=DEFAULT_SAMPLES,
        help=f"critic reference samples{each} (default {DEFAULT_SAMPLES})",
    )
    p.add_argument(
        "--probes",
        type=positive_int,
        default=DEFAULT_PROBES,
        help=f"actor probe states{each} (default {DEFAULT_PROBES})",
    )
    p.add_argument("--device", default="cpu", choices=DEVICES, help="where the losses are evaluated")


def add_output_options(p: argparse.ArgumentParser) -> None:
    """``--no-progress`` and ``--force``."""
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")


def add_analyze(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "analyze",
        help="loss landscapes and TD trajectories of a recorded run, as an .rrd",
        description="Compute the paper's four indices for RUN.mcap and write OUT.rrd (it opens "
        "together with the training run's .rrd), OUT.npz and OUT.md.",
    )
    p.add_argument("run", type=Path, help="a recording written by `landscape train`")
    p.add_argument("-o", "--output", type=Path, default=None, help="output .rrd (default RUN.analysis.rrd)")
    add_analysis_options(p)
    p.add_argument(
        "--ray",
        action="store_true",
        help="the grids, timeline surfaces and Hessians as Ray tasks of one thread each (the numbers of "
        "OMP_NUM_THREADS=1 landscape analyze, to the bit), on a local Ray cluster started for it, or on "
        "--address's",
    )
    p.add_argument(
        "--address",
        default=None,
        help="with --ray: join this Ray cluster (auto or HOST:PORT); default: a local cluster for this run",
    )
    add_output_options(p)
    return run_analyze


def add_analysis_options(p: argparse.ArgumentParser) -> None:
    """What the analysis computes (:class:`analysis.run.AnalysisOptions`, read back by
    :func:`analysis_options`): the grid, the critic, the extra surfaces and indices, the budgets."""
    add_grid_options(p)
    p.add_argument(
        "--critic",
        default="critic",
        help="which recorded critic to show and judge the actor by (default critic; critic2: a TD3/SAC twin)",
    )
    p.add_argument(
        "--critic-output",
        type=int,
        default=0,
        help="which output of a multi-output critic (default 0; 1: SB3's second Q-head)",
    )
    p.add_argument(
        "--trained-loss",
        action="store_true",
        help="also show the loss each network trains on (the critic's Huber or ½e², the actor's with its "
        "L2 term) beside the paper's, on the same planes",
    )
    p.add_argument(
        "--entropy",
        action="store_true",
        help="the actor's surface with SAC's entropy term, mean α log π(ã|x) − Q(x, ã) (needs a stochastic "
        "actor recorded with its distribution, as the SB3 callback records SAC); default: the mean action",
    )
    p.add_argument(
        "--timeline",
        type=positive_int,
        default=0,
        metavar="K",
        help="also K landscapes of each network along training, at evenly spaced checkpoints, each on the "
        "samples of its own part of the run, on the run's planes (scrub the step timeline to animate them)",
    )
    p.add_argument(
        "--directions",
        default="pca",
        choices=("pca", "random", "hessian"),
        help="the planes: the trajectory's PCA (default), filter-normalised random directions, or the top "
        "two Hessian eigenvectors at the final checkpoint",
    )
    p.add_argument(
        "--hessian",
        action="store_true",
        help="the Hessian's λ_max, λ_min, λ_min/λ_max and trace (Lanczos, Hutchinson) at the final "
        "checkpoints, and with --timeline at each of its checkpoints",
    )
    p.add_argument(
        "--checkpoints",
        default="all",
        choices=("all", "episode-ends"),
        help="which recorded weights make the trajectories and planes: all (default) or the paper's set, "
        "the weights at each episode's end",
    )
    p.add_argument(
        "--truth",
        action="store_true",
        help="also the true cost of every policy on the actor's plane, by greedy flights of the recorded "
        "task from --truth-probes start states, beside the critic's view, with their rank correlation and "
        "gradient cosine (a user's run needs its Gymnasium environment recorded)",
    )
    p.add_argument(
        "--truth-probes",
        type=positive_int,
        default=DEFAULT_TRUTH_PROBES,
        metavar="N",
        help=f"start states of the true-cost flights (default {DEFAULT_TRUTH_PROBES})",
    )
    p.add_argument(
        "--truth-horizon",
        type=positive_int,
        default=None,
        metavar="STEPS",
        help="steps of a true-cost flight (default: until γ^t < 1e-3, at most the episode's limit)",
    )
    p.add_argument(
        "--truth-stride",
        type=positive_int,
        default=1,
        metavar="K",
        help="the truth on every K-th grid point of each axis (default 1: every point)",
    )
    p.add_argument(
        "--starts",
        type=int,
        default=0,
        metavar="N",
        help="also fly the final actor from N random start states (a spacecraft run; as `landscape evaluate` "
        "with its defaults, which also writes each start's outcome as a stream); default 0: none",
    )
    add_budget_options(p)


def add_budget_options(p: argparse.ArgumentParser) -> None:
    """``--max-memory`` and ``--max-flops``: what evaluating the recorded networks may cost."""
    p.add_argument(
        "--max-memory",
        type=memory_size,
        default=None,
        metavar="SIZE",
        help="memory one evaluation of the networks may take (e.g. 512M, 4G; default a quarter of the "
        "memory available): larger evaluations run in chunks of samples, a network that needs more "
        "for one sample is refused",
    )
    p.add_argument(
        "--max-flops",
        type=positive_float,
        default=DEFAULT_FLOPS,
        metavar="N",
        help=f"floating-point operations the analysis may take (default {DEFAULT_FLOPS:.1e}, a few minutes "
        "on two cores): an analysis estimated to need more is refused before any work",
    )


def memory_size(text: str) -> int:
    try:
        return parse_size(text)
    except AnalysisError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def analysis_options(args: argparse.Namespace):
    """The :class:`analysis.run.AnalysisOptions` of :func:`add_analysis_options`'s arguments."""
    from analysis.run import AnalysisOptions

    return AnalysisOptions(
        resolution=grid_resolution(args.resolution),
        samples=args.samples,
        probes=args.probes,
        device=args.device,
        trained_loss=args.trained_loss,
        critic=args.critic,
        critic_output=args.critic_output,
        entropy=args.entropy,
        timeline=args.timeline,
        directions=args.directions,
        hessian=args.hessian,
        progress=not args.no_progress,
        checkpoints=args.checkpoints,
        max_memory=args.max_memory,
        max_flops=args.max_flops,
        truth=args.truth,
        truth_probes=args.truth_probes,
        truth_horizon=args.truth_horizon,
        truth_stride=args.truth_stride,
        starts=args.starts,
    )


def run_analyze(args: argparse.Namespace) -> int:
    import functools
    import time

    from landscape.analyze import analyse_file

    options = analysis_options(args)
    if args.address is not None and not args.ray:
        raise UsageError("--address joins a Ray cluster for --ray: add --ray")
    analyse = analyse_file
    if args.ray:  # the same call, its grids, timeline and Hessians as Ray tasks
        from landscape.ray_analysis import analyse_file_on_ray

        analyse = functools.partial(analyse_file_on_ray, address=args.address)
    t0 = time.perf_counter()
    result, out = analyse(args.run, args.output, options, force=args.force)
    print(f"analysed {args.run} in {time.perf_counter() - t0:.1f} s")
    print_analysis(args.run, result, out)
    return 0


def print_analysis(run: Path, result, out: Path, also: tuple[Path, ...] = ()) -> None:
    """The analysis's summary lines, the files written and how to open them (with the training
    run's own .rrd when it was recorded, and ``also``)."""
    from landscape.outputs import written_summary
    from landscape.reports.analysis import summary_lines

    for line in summary_lines(result):
        print(line)
    print(written_summary([out, out.with_suffix(".npz"), out.with_suffix(".md")]))
    run_rrd = run.with_suffix(".rrd")
    files = [p for p in (run_rrd, *also) if p.exists()] + [out]
    print("open with: rerun " + " ".join(str(p) for p in files))
