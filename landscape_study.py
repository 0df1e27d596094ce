"""`landscape study`: the paper's experiment end to end - train, analyse, compare, report.

Trains every (variant, seed) of the study in one lockstep run (agents/), analyses each recording
(analysis/, from the MCAP files only), and writes ``study.rrd`` - one tab per variant with the
paper's figure set and a comparison tab - and ``report.md``, which sets our numbers beside what the
paper reports and says where they agree.

The study folder is built as ``OUT.partial-*`` and moved into place only when complete, so a study
that fails or is interrupted never leaves a half-written folder, and ``--force`` replaces a previous
study only by a complete new one.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.config import VARIANTS
from agents.train import format_summary, output_paths, train_agents
from analysis.run import RunAnalysis, analyse, log_run
from telemetry import open_recording
from telemetry.errors import RecordingExistsError

#: The quick look: long enough for the delayed actors to leave their 10,000-step freeze.
QUICK = {"episodes": 30, "steps": 2500}
#: What the paper reports (Section 3), for the comparison in the report.
PAPER = {
    "basic": {"fails": True, "saturates": True, "actor_pc1": 0.972},
    "target": {"fails": True, "saturates": True, "actor_pc1": 0.97},
    "stabilized-tps": {"fails": True, "saturates": True, "actor_pc1": 0.86},
    "stabilized": {"fails": True, "saturates": True, "actor_pc1": None},
}
#: Our reading of "fails": the last episode terminated or ended more than this far from the target.
FAIL_ERROR_DEG = 5.0
#: Our reading of "torques saturate": at least this share of the last episode's torques at the limit.
SATURATION_SHARE = 0.5
STUDY_FILES = ("study.rrd", "report.md")
SPAWN_PORT = 9876


def _listening(host: str, port: int, timeout: float) -> bool:
    """Whether something accepts TCP connections on host:port within ``timeout`` seconds."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.2)
    return False


@dataclass
class StudyResult:
    out: Path
    analyses: dict[str, list[RunAnalysis]]  # variant -> one per seed
    train_seconds: float
    analysis_seconds: float


def previous_study(out: Path) -> bool:
    return out.exists() and (any((out / f).exists() for f in STUDY_FILES) or any(out.glob("*.mcap")))


def run_study(
    variants: list[str],
    seeds: list[int],
    *,
    episodes: int,
    steps: int,
    out: Path,
    force: bool = False,
    spawn: bool = False,
    resolution: int = 51,
    samples: int = 2048,
    progress: bool = True,
) -> StudyResult:
    """Train, analyse and report; returns where everything went."""
    if out.exists() and not out.is_dir():
        raise RecordingExistsError(out, "exists and is not a directory")
    if previous_study(out) and not force:
        raise RecordingExistsError(out, "holds a previous study; refusing to overwrite it (use --force)")
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=out.name + ".partial-", dir=out.parent))
    try:
        result = _build(variants, seeds, episodes, steps, work, spawn, resolution, samples, progress, out)
        if out.exists():  # replace the previous study only now that the new one is complete
            old = out.with_name(out.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            work.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            work.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    result.out = out
    for runs in result.analyses.values():
        for a in runs:
            a.recording_path = out / a.recording_path.name
    return result


def _build(variants, seeds, episodes, steps, work, spawn, resolution, samples, progress, out) -> StudyResult:
    import rerun as rr

    live_url = None
    if spawn:
        rr.init("rl-landscape")  # spawn() is a no-op until the SDK is initialised
        rr.spawn(connect=False, port=SPAWN_PORT)
        if not _listening("127.0.0.1", SPAWN_PORT, timeout=10.0):
            raise RecordingExistsError(
                out,
                f"--spawn: no Rerun viewer came up on 127.0.0.1:{SPAWN_PORT} (no "
                "display?); run without --spawn and open study.rrd afterwards",
            )
        live_url = f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"
    agents = output_paths(work, [VARIANTS[v] for v in variants], seeds)
    print(
        f"[1/3] training {len(agents)} runs in lockstep ({len(variants)} variants × {len(seeds)} seeds, "
        f"{episodes} episodes × {steps} steps)",
        file=sys.stderr,
    )
    t0 = time.perf_counter()
    summaries = train_agents(
        agents,
        episodes=episodes,
        steps=steps,
        weights_every=_weights_every(episodes, steps),
        progress=progress,
        live_url=live_url,
    )
    train_s = time.perf_counter() - t0
    print(format_summary(summaries).replace(str(work), str(out)), file=sys.stderr)
    print(f"[2/3] analysing {len(agents)} recordings", file=sys.stderr)
    t0 = time.perf_counter()
    analyses: dict[str, list[RunAnalysis]] = {v: [] for v in variants}
    from tqdm import tqdm

    for agent in tqdm(agents, disable=not progress, file=sys.stderr, unit="run", desc="analysing"):
        with open_recording(agent.path) as rec:
            analyses[agent.config.name].append(analyse(rec, resolution=resolution, samples=samples))
    analysis_s = time.perf_counter() - t0
    print("[3/3] writing study.rrd and report.md", file=sys.stderr)
    result = StudyResult(work, analyses, train_s, analysis_s)
    markdown = report(result, episodes, steps, seeds)
    write_study_rrd(result, work / "study.rrd", markdown, live_url)
    (work / "report.md").write_text(markdown)
    return result


def _weights_every(episodes: int, steps: int) -> int:
    """About 1,000 strided checkpoints per run (plus one per episode end), at most every 500 steps."""
    return max(1, min(500, episodes * steps // 1000))


# --- study.rrd ---------------------------------------------------------------------------------------


def _root(variant: str, seed: int) -> str:
    return f"{variant}/seed{seed}"


def write_study_rrd(result: StudyResult, path: Path, markdown: str, live_url: str | None = None) -> None:
    import rerun as rr

    rec = rr.RecordingStream("rl-landscape", recording_id=f"study-{time.strftime('%Y%m%dT%H%M%S')}")
    bp = study_blueprint(result)
    if live_url:
        rec.set_sinks(rr.FileSink(str(path)), rr.GrpcSink(live_url), default_blueprint=bp)
    else:
        rec.save(str(path), default_blueprint=bp)
    for variant, runs in result.analyses.items():
        for a in runs:
            seed = a.label.rsplit("seed", 1)[-1]
            log_run(rec, _root(variant, int(seed) if seed.isdigit() else 0), a)
    log_comparison(rec, result)
    rec.log(
        "report",
        rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    rec.flush()
    rec.disconnect()


def log_comparison(rec, result: StudyResult) -> None:
    """TD by episode of all variants overlaid (mean ± spread over seeds), and bar charts."""
    import rerun as rr

    from analysis.rerun_log import colormap, td_plot_strips

    finals, saturations, curves = [], [], []
    for variant, runs in result.analyses.items():
        rows = [a.td_by_episode for a in runs]
        n = min(len(r["mean_abs_td"]) for r in rows)
        stack = np.stack([np.asarray(r["mean_abs_td"][:n], float) for r in rows])
        times = [rr.TimeColumn("episode", sequence=np.arange(n))]
        mean = stack.mean(axis=0)
        curves.append((variant, mean, stack.std(axis=0) if len(runs) > 1 else None))
        rec.send_columns(
            f"comparison/td_by_episode/{variant}/mean_abs_td",
            indexes=times,
            columns=rr.Scalars.columns(scalars=mean.copy()),
        )
        if len(runs) > 1:
            spread = stack.std(axis=0)
            for name, values in (("plus_std", mean + spread), ("minus_std", mean - spread)):
                rec.send_columns(
                    f"comparison/td_by_episode/{variant}/{name}",
                    indexes=times,
                    columns=rr.Scalars.columns(scalars=values.copy()),
                )
        finals.append(np.mean([np.rad2deg(r["final_attitude_error"][-1]) for r in rows]))
        saturations.append(np.mean([r["saturation_fraction"][-1] for r in rows]))
    n = min(len(c[1]) for c in curves)
    series, labels, colours = [], [], []
    for k, (variant, mean, spread) in enumerate(curves):
        colour = colormap(np.array([k / max(len(curves) - 1, 1)]))[0].tolist()
        series.append(mean[:n]), labels.append(f"{variant}: mean |TD|"), colours.append(colour)
        if spread is not None:
            for sign in (1, -1):
                series.append(mean[:n] + sign * spread[:n])
                labels.append(f"{variant}: ±std over seeds"), colours.append([*colour, 90])
    strips, _ = td_plot_strips(np.arange(n), series, max(n, 2) * 0.5)
    rec.log("comparison/td_plot", rr.LineStrips2D(strips, colors=colours, labels=labels), static=True)
    rec.log("comparison/final_attitude_error_deg", rr.BarChart(np.array(finals)), static=True)
    rec.log("comparison/torque_saturation", rr.BarChart(np.array(saturations)), static=True)
    legend = "Bars, left to right: " + ", ".join(result.analyses)
    rec.log("comparison/legend", rr.TextDocument(legend), static=True)


def study_blueprint(result: StudyResult):
    import rerun.blueprint as rrb

    tabs = []
    for variant, runs in result.analyses.items():
        seed = runs[0].label.rsplit("seed", 1)[-1]
        root = _root(variant, int(seed) if seed.isdigit() else 0)
        tabs.append(
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        origin=f"{root}/last_episode/quaternion", name="Quaternion (last episode)"
                    ),
                    rrb.TimeSeriesView(
                        origin=f"{root}/last_episode/angular_velocity", name="Angular velocity"
                    ),
                    rrb.TimeSeriesView(origin=f"{root}/last_episode/torque", name="Control torque"),
                ),
                rrb.Horizontal(
                    rrb.Spatial3DView(origin=f"{root}/critic_landscape", name="Critic match loss landscape"),
                    rrb.Spatial3DView(origin=f"{root}/actor_landscape", name="Actor loss landscape"),
                ),
                rrb.Horizontal(
                    rrb.Spatial2DView(origin=f"{root}/td_by_episode/plot", name="TD by episode (mean ± std)"),
                    rrb.Spatial3DView(
                        origin=f"{root}/time_td_actor_pc1", name="Actor weight with time and TD"
                    ),
                    rrb.Spatial2DView(origin=f"{root}/state_td", name="State with TD"),
                ),
                name=variant,
            )
        )
    comparison = rrb.Vertical(
        rrb.Spatial2DView(
            origin="comparison/td_plot", name="Mean |TD| by episode, all variants (± std over seeds)"
        ),
        rrb.Horizontal(
            rrb.BarChartView(origin="comparison/final_attitude_error_deg", name="Final attitude error [deg]"),
            rrb.BarChartView(origin="comparison/torque_saturation", name="Torque saturation (last episode)"),
            rrb.TextDocumentView(origin="comparison/legend", name="Legend"),
        ),
        name="comparison",
    )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, comparison, rrb.TextDocumentView(origin="report", name="report")),
        collapse_panels=True,
    )


# --- report.md ----------------------------------------------------------------------------------------


def _stat(values: list[float], fmt: str) -> str:
    if values and all(np.isinf(v) for v in values):
        return "inf"
    values = [v for v in values if np.isfinite(v)]
    if not values:
        return "nan"
    if len(values) == 1:
        return format(values[0], fmt)
    return f"{format(float(np.mean(values)), fmt)} ± {format(float(np.std(values)), fmt)}"


def _agreement(hits: int, total: int) -> str:
    """How many of ``total`` runs show what the paper reports, in words."""
    return "agrees" if hits == total else "does not agree" if hits == 0 else "partly agrees"


def report(result: StudyResult, episodes, steps, seeds) -> str:
    lines = ["# rl-landscape study: ADHDP variants on spacecraft attitude control", ""]
    lines += [
        f"{len(result.analyses)} variants × {len(seeds)} seed(s) ({', '.join(map(str, seeds))}), "
        f"{episodes} episodes × {steps} steps of 0.01 s; training {result.train_seconds:.0f} s, "
        f"analysis {result.analysis_seconds:.0f} s.",
        "",
    ]
    lines += [
        "Values are mean ± spread over seeds. 'Fails' means the last episode terminated or ended more than "
        f"{FAIL_ERROR_DEG:g}° from the target; 'saturates' means ≥ {SATURATION_SHARE:.0%} of the last "
        "episode's torque components at the 0.5 N·m limit.",
        "",
    ]
    head = (
        "| variant | outcome (last episode) | torque saturation | final error [deg] | mean abs TD | "
        "actor PC1 var. | critic sharpness | critic anisotropy | actor sharpness | actor anisotropy |"
    )
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    verdicts = []
    for variant, runs in result.analyses.items():
        tds = [a.td_by_episode for a in runs]
        failed = [
            bool(t["terminated"][-1]) or np.rad2deg(t["final_attitude_error"][-1]) > FAIL_ERROR_DEG
            for t in tds
        ]
        terminated = sum(bool(t["terminated"][-1]) for t in tds)
        outcome = f"{sum(failed)}/{len(runs)} fail" + (f" ({terminated} terminated)" if terminated else "")
        sat = [float(t["saturation_fraction"][-1]) for t in tds]
        lines.append(
            f"| {variant} | {outcome} | {_stat(sat, '.1%')} | "
            f"{_stat([np.rad2deg(t['final_attitude_error'][-1]) for t in tds], '.1f')} | "
            f"{_stat([float(t['mean_abs_td'][-1]) for t in tds], '.3g')} | "
            f"{_stat([a.actor_td.explained_variance for a in runs], '.1%')} | "
            f"{_stat([a.critic_indices['sharpness'] for a in runs], '.3g')} | "
            f"{_stat([a.critic_indices['anisotropy'] for a in runs], '.3g')} | "
            f"{_stat([a.actor_indices['sharpness'] for a in runs], '.3g')} | "
            f"{_stat([a.actor_indices['anisotropy'] for a in runs], '.3g')} |"
        )
        verdicts.append((variant, failed, sat, [a.actor_td.explained_variance for a in runs], runs))
    lines += ["", "## Against the paper", ""]
    n_seeds = max(len(v[1]) for v in verdicts)
    for variant, failed, sat, pc1, _runs in verdicts:
        paper = PAPER.get(variant, {})
        saturating = sum(s >= SATURATION_SHARE for s in sat)
        parts = [
            f"**{variant}**: the paper reports failure; we see {sum(failed)}/{len(failed)} runs fail "
            f"({_agreement(sum(failed), len(failed))}).",
            f"Paper: torques saturate; we see saturation in {saturating}/{len(sat)} runs "
            f"({_stat(sat, '.1%')}) — {_agreement(saturating, len(sat))}.",
        ]
        if paper.get("actor_pc1") is not None:
            mean_pc1 = float(np.mean(pc1))
            close = abs(mean_pc1 - paper["actor_pc1"]) <= 0.05
            parts.append(
                f"Paper: actor PC1 explains ~{paper['actor_pc1']:.0%}; we get {_stat(pc1, '.1%')} — "
                f"{'agrees (within 5 points)' if close else 'differs'}."
            )
        lines += [" ".join(parts), ""]
    if "stabilized" in result.analyses and "stabilized-tps" in result.analyses:
        with_tps = [a.critic_indices["sharpness"] for a in result.analyses["stabilized-tps"]]
        without = [a.critic_indices["sharpness"] for a in result.analyses["stabilized"]]
        pairs = sum(w > t for w, t in zip(without, with_tps))
        lines += [
            f"**TPS and critic sharpness**: the paper reports a sharper critic match-loss surface without "
            f"target-policy smoothing. Our critic sharpness: without TPS {_stat(without, '.3g')}, with TPS "
            f"{_stat(with_tps, '.3g')}; sharper without TPS in {pairs}/{len(with_tps)} seed pair(s) — "
            f"{'agrees' if pairs == len(with_tps) else 'does not agree' if pairs == 0 else 'partly agrees'}.",
            "",
        ]
    if n_seeds > 1:
        lines += [
            f"With {n_seeds} seeds, a finding counts as robust when every seed agrees (the counts above).",
            "",
        ]
    lines += [
        "Open `study.rrd` in the Rerun viewer for the figures: one tab per variant (last-episode "
        "quaternion, angular velocity and torque; critic match loss and actor loss landscapes; TD by "
        "episode; time–TD–actor PC1; state–TD) and a comparison tab.",
        "",
    ]
    return "\n".join(lines)


# --- command line ---------------------------------------------------------------------------------------


def add_study(sub):
    p = sub.add_parser(
        "study",
        help="reproduce the paper: train all variants, analyse, compare, report",
        description="Train the paper's ADHDP variants (in lockstep), analyse every run and write "
        "OUT/study.rrd (open it with `rerun`) and OUT/report.md beside the per-run recordings.",
    )
    p.add_argument("--variants", default="all", help="all, or a comma list of variants")
    p.add_argument("--seeds", default="0", help="seeds: 0, 0-3 or 0,2,5 (default 0)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per run (default 100; --quick: 30)")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default 5000; --quick: 2500)")
    p.add_argument("--out", type=Path, default=Path("runs/study"), help="output folder (default runs/study)")
    p.add_argument("--quick", action="store_true", help="a few-minute version for a first look")
    p.add_argument("--spawn", action="store_true", help="also stream to a live Rerun viewer while training")
    p.add_argument(
        "--resolution", type=int, default=51, help="landscape grid points per axis, odd (default 51)"
    )
    p.add_argument("--force", action="store_true", help="replace a previous study in OUT")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return run_study_command


def run_study_command(args) -> int:
    from agents.cli import UsageError, parse_seeds, parse_variants
    from analysis.core import AnalysisError

    variants = parse_variants(args.variants)
    seeds = parse_seeds(args.seeds)
    episodes = args.episodes if args.episodes is not None else (QUICK["episodes"] if args.quick else 100)
    steps = args.steps if args.steps is not None else (QUICK["steps"] if args.quick else 5000)
    if episodes < 1 or steps < 1:
        raise UsageError(f"--episodes and --steps must be positive, got {episodes} and {steps}")
    if args.resolution < 3 or args.resolution % 2 == 0:
        raise AnalysisError(f"--resolution must be odd and >= 3, got {args.resolution}")
    t0 = time.perf_counter()
    result = run_study(
        variants,
        seeds,
        episodes=episodes,
        steps=steps,
        out=args.out,
        force=args.force,
        spawn=args.spawn,
        resolution=args.resolution,
        progress=not args.no_progress,
    )
    total = time.perf_counter() - t0
    print(
        f"study done in {total:.0f} s (training {result.train_seconds:.0f} s, analysis "
        f"{result.analysis_seconds:.0f} s)"
    )
    print(f"  report:     {result.out / 'report.md'}")
    print(f"  recording:  {result.out / 'study.rrd'}")
    print(f"  runs:       {result.out}/<variant>-seed<N>.mcap (+ .rrd)")
    print(f"open it with: rerun {result.out / 'study.rrd'}")
    print(f"or in a browser: rerun --web-viewer --bind 127.0.0.1 {result.out / 'study.rrd'}")
    return 0
