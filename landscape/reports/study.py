"""``report.md`` of a study: our numbers per variant, set beside what the paper reports."""

from __future__ import annotations

import numpy as np

from analysis.stats import spearman
from landscape.study_result import StudyResult, StudyRun

#: The variants of the paper's Table 2 (the others, e.g. ``remedy``, are ours).
PAPER_VARIANTS = ("basic", "target", "stabilized-tps", "stabilized")
#: Share of the weight variance the actor's PC1 explains in the paper (Section 3), where it says.
PAPER_ACTOR_PC1 = {"basic": 0.972, "target": 0.97, "stabilized-tps": 0.86}
#: Our reading of "fails": the last episode terminated or ended more than this far from the target.
FAIL_ERROR_DEG = 5.0
#: Our reading of "torques saturate": at least this share of the last episode's torques at the limit.
SATURATION_SHARE = 0.5
#: How close (in share of variance) our actor PC1 must be to the paper's to count as agreeing.
PC1_TOLERANCE = 0.05


def _finite(values: list[float | None]) -> list[float]:
    return [v for v in values if v is not None and np.isfinite(v)]


def _stat(values: list[float], fmt: str) -> str:
    """Mean ± spread over seeds (one value alone as it is); non-finite values are left out."""
    values = _finite(values)
    if not values:
        return "–"
    if len(values) == 1:
        return format(values[0], fmt)
    return f"{format(float(np.mean(values)), fmt)} ± {format(float(np.std(values)), fmt)}"


def _mean(values: list[float | None]) -> str:
    """The mean of the finite values, "–" for none."""
    finite = _finite(values)
    return f"{np.mean(finite):.3g}" if finite else "–"


def _evaluations(runs: list[StudyRun]) -> list[dict]:
    """The greedy evaluation outcomes of the runs that recorded one."""
    return [r.analysis.evaluation for r in runs if r.analysis.evaluation is not None]


def _agreement(hits: int, total: int) -> str:
    """How many of ``total`` runs show what the paper reports, in words."""
    return "agrees" if hits == total else "does not agree" if hits == 0 else "partly agrees"


def _failed(run: StudyRun) -> bool:
    td = run.analysis.td_by_episode
    return bool(td["terminated"][-1]) or td["final_attitude_error_deg"][-1] > FAIL_ERROR_DEG


def _last(run: StudyRun, key: str) -> float:
    return float(run.analysis.td_by_episode[key][-1])


def _index(runs: list[StudyRun], network: str, name: str) -> list[float]:
    """An index of every run; ``None`` where it is not a number (e.g. anisotropy of a flat surface)."""
    key = "critic_indices" if network == "critic" else "actor_indices"
    values = [getattr(r.analysis, key).get(name) for r in runs]
    return [v if isinstance(v, (int, float)) else None for v in values]


def _anisotropy(runs: list[StudyRun], network: str) -> str:
    values = _index(runs, network, "anisotropy")
    flat = sum(v is None or not np.isfinite(v) for v in values)
    if not flat:
        return _stat(values, ".3g")
    note = f"flat in one direction in {flat}/{len(runs)}"
    return note if flat == len(runs) else f"{_stat(values, '.3g')}; {note}"


def _actor_pc1(runs: list[StudyRun]) -> list[float | None]:
    """Actor PC1's share of the weight variance per run; None for an actor that never moved."""
    return [None if r.analysis.actor_td.frozen else r.analysis.actor_td.explained_variance for r in runs]


#: The state–TD "peak": this percentile of |TD| over the recorded states (in the cost's own units).
TD_PEAK_PERCENTILE = 99


def _td_peak(run: StudyRun) -> float:
    td = np.abs(run.analysis.state_td.td_error[np.isfinite(run.analysis.state_td.td_error)])
    return float(np.percentile(td, TD_PEAK_PERCENTILE)) * run.analysis.cost_scale if len(td) else float("nan")


def _lambda_max(runs: list[StudyRun], network: str) -> list[float | None]:
    return [r.analysis.curvature[network].lambda_max if r.analysis.curvature else None for r in runs]


def _landscape_lines(result: StudyResult) -> list[str]:
    """The landscape indices of every variant side by side, and a test of the paper's explanation
    (an anisotropic, wedge-shaped actor valley goes with saturated torques) across all runs."""
    hessian = any(r.analysis.curvature for runs in result.runs.values() for r in runs)
    head = (
        "| variant | greedy successes | critic sharpness | critic anisotropy | actor anisotropy | "
        f"critic basin | actor basin | actor PC1 var. | state–TD peak abs TD (p{TD_PEAK_PERCENTILE}, cost) |"
        + (" critic λ_max | actor λ_max |" if hessian else "")
    )
    lines = ["", "## The landscapes side by side", "", head, "|" + "---|" * (head.count("|") - 1)]
    for variant, runs in result.runs.items():
        evals = _evaluations(runs)
        row = (
            f"| {variant} | {sum(e['success'] for e in evals)}/{len(runs)} | "
            f"{_stat(_index(runs, 'critic', 'sharpness'), '.3g')} | {_anisotropy(runs, 'critic')} | "
            f"{_anisotropy(runs, 'actor')} | {_stat(_index(runs, 'critic', 'basin_fraction'), '.2f')} | "
            f"{_stat(_index(runs, 'actor', 'basin_fraction'), '.2f')} | {_stat(_actor_pc1(runs), '.1%')} | "
            f"{_stat([_td_peak(r) for r in runs], '.3g')} |"
        )
        if hessian:
            row += (
                f" {_stat(_lambda_max(runs, 'critic'), '.3g')} | {_stat(_lambda_max(runs, 'actor'), '.3g')} |"
            )
        lines.append(row)
    ours = [v for v in result.runs if v not in PAPER_VARIANTS]
    paper = [r for v, runs in result.runs.items() if v in PAPER_VARIANTS for r in runs]
    paper_evals = _evaluations(paper)
    for variant in ours if paper else ():
        runs = result.runs[variant]
        evals = _evaluations(runs)
        lines += [
            "",
            f"**{variant} against the paper's variants** (mean over its runs vs over theirs): greedy "
            f"episodes not terminated {sum(not e['terminated'] for e in evals)}/{len(runs)} vs "
            f"{sum(not e['terminated'] for e in paper_evals)}/{len(paper)}; last-episode saturation "
            f"{_mean([_last(r, 'saturation_fraction') for r in runs])} vs "
            f"{_mean([_last(r, 'saturation_fraction') for r in paper])}; actor anisotropy "
            f"{_mean(_index(runs, 'actor', 'anisotropy'))} vs {_mean(_index(paper, 'actor', 'anisotropy'))}; "
            f"critic sharpness {_mean(_index(runs, 'critic', 'sharpness'))} vs "
            f"{_mean(_index(paper, 'critic', 'sharpness'))}; actor basin "
            f"{_mean(_index(runs, 'actor', 'basin_fraction'))} vs "
            f"{_mean(_index(paper, 'actor', 'basin_fraction'))}.",
        ]
        if any(e["success"] for e in evals):
            lines += ["", _why_it_works(variant, runs, paper)]
    pairs = [
        (a, _last(r, "saturation_fraction"))
        for runs in result.runs.values()
        for r, a in zip(runs, _index(runs, "actor", "anisotropy"))
        if a is not None and np.isfinite(a) and np.isfinite(_last(r, "saturation_fraction"))
    ]
    lines.append("")
    if len(pairs) >= 4 and len({p[1] for p in pairs}) > 1 and len({p[0] for p in pairs}) > 1:
        rho, p_value = spearman([p[0] for p in pairs], [p[1] for p in pairs])
        verdict = (
            "supports" if rho > 0 and p_value < 0.05 else "contradicts" if rho < 0 and p_value < 0.05 else
            "neither supports nor contradicts"
        )  # fmt: skip
        lines.append(
            f"The paper's explanation, an anisotropic (wedge-shaped) actor valley that drives torques to "
            f"saturation, tested across all {len(pairs)} runs with a finite actor anisotropy: Spearman "
            f"ρ(actor anisotropy, last-episode saturation) = {rho:.2f} (p = {p_value:.2g}) — the data "
            f"{verdict} it."
        )
    else:
        lines.append(
            "Too few runs with a finite actor anisotropy and varying saturation to test the paper's "
            "explanation (an anisotropic actor valley goes with saturation) across runs."
        )
    return lines


def _why_it_works(variant: str, runs: list[StudyRun], paper: list[StudyRun]) -> str:
    """For a variant of ours that succeeds: what it is, and whether the paper's explanation (an
    anisotropic, wedge-shaped actor valley drives the torques to saturation) fits it."""
    from agents.config import VARIANTS
    from agents.learners import learner_kind

    evals = _evaluations(runs)
    successes = sum(e["success"] for e in evals)
    text = f"**Why {variant} works, in the landscapes** ({successes}/{len(runs)} greedy successes)."
    config = VARIANTS.get(variant)
    if config is not None:
        actor = "a linear actor" if config.actor_form == "linear" else "the paper's MLP actor"
        text += f" It has {learner_kind(config).description} and {actor}."
    ours, theirs = _finite(_index(runs, "actor", "anisotropy")), _finite(_index(paper, "actor", "anisotropy"))
    saturation = [_finite([_last(r, "saturation_fraction") for r in rs]) for rs in (runs, paper)]
    flat = sum(v is None for v in _index(runs, "actor", "anisotropy"))
    if flat == len(runs) and all(saturation):
        s, t = float(np.mean(saturation[0])), float(np.mean(saturation[1]))
        return text + (
            f" Its actor valley is flat in one direction in {flat}/{len(runs)} runs (a curvature float32 "
            "cannot resolve at this grid's spacing: as anisotropic as the index can say), and its "
            f"last-episode torques saturate {s:.1%} (the paper's variants: {t:.1%}): "
            + ("an anisotropic valley without saturation — not what the paper's explanation predicts."
               if s < t else "consistent with the paper's explanation.")
        )  # fmt: skip
    if not (ours and theirs and all(saturation)):
        return text + " Too few finite actor anisotropies to set it beside the paper's explanation."
    a, b = float(np.mean(ours)), float(np.mean(theirs))
    s, t = float(np.mean(saturation[0])), float(np.mean(saturation[1]))
    fits = a < b and s < t
    return text + (
        f" Its actor valley is {'less' if a < b else 'more'} anisotropic than the paper variants' "
        f"(mean {a:.3g} vs {b:.3g}) and its last-episode torques saturate "
        f"{'less' if s < t else 'as much or more'} "
        f"({s:.1%} vs {t:.1%}): {'consistent with' if fits else 'not explained by'} the paper's explanation "
        "that an anisotropic, wedge-shaped actor valley drives the torques to saturation. (The actors' "
        "weight spaces may differ in size: anisotropy compares the valleys' shapes, not their scales.)"
    )


def _evaluation_lines(result: StudyResult) -> list[str]:
    """The greedy evaluation episode of every run (recorded after training: no noise, no learning),
    its success count per variant computed from the evaluation streams."""
    from analysis.trajectories import SuccessCriteria

    c = SuccessCriteria()
    lines = [
        "",
        "## Greedy evaluation after training",
        "",
        "One episode per run from the paper's start state with the final actor: no exploration noise, no "
        f"learning. Success: final attitude error < {c.attitude_error_deg:g}°, ‖ω‖ < {c.angular_rate:g} "
        f"rad/s, no termination and < {c.saturation_fraction:.0%} of its torque components at the limit.",
        "",
        "| variant | successes | terminated | final error [deg] | final ‖ω‖ [rad/s] | torque saturation | "
        "last training episode: final error [deg] |",
        "|---|---|---|---|---|---|---|",
    ]
    for variant, runs in result.runs.items():
        evals = _evaluations(runs)
        if not evals:
            lines.append(f"| {variant} | not recorded (diverged or stopped early) | | | | | |")
            continue
        lines.append(
            f"| {variant} | {sum(e['success'] for e in evals)}/{len(runs)} | "
            f"{sum(e['terminated'] for e in evals)}/{len(evals)} | "
            f"{_stat([e['final_attitude_error_deg'] for e in evals], '.3g')} | "
            f"{_stat([e['final_angular_rate'] for e in evals], '.3g')} | "
            f"{_stat([e['saturation_fraction'] for e in evals], '.1%')} | "
            f"{_stat([_last(r, 'final_attitude_error_deg') for r in runs], '.1f')} |"
        )
    return lines


def _truth_lines(result: StudyResult) -> list[str]:
    """Per variant: does the critic's landscape agree with the true cost, and does the controller
    regulate from random start states?"""
    analyses = [r.analysis for runs in result.runs.values() for r in runs]
    truths = [a.truth for a in analyses if a.truth is not None]
    starts = [a.generalisation for a in analyses if a.generalisation is not None]
    if not truths and not starts:
        return []
    t, e = (truths or [None])[0], (starts or [None])[0]
    lines = ["", "## Does the critic tell the actor the truth? And from other start states?", ""]
    if t is not None:
        lines.append(
            f"Truth: the discounted cost-to-go of each policy on the actor's plane ({t.truth.shape[0]} × "
            f"{t.truth.shape[1]} points of its grid), flown greedily for {t.horizon} steps from "
            f"{t.start_source}; "
            "the critic's view: mean Ĵ(x, π(x)) on the same starts, in the same units. ρ: Spearman's rank "
            "correlation of the two surfaces; cosine: between the critic's policy gradient and the true "
            "cost's (central differences) at the final actor, in the plane's two and four random directions."
        )
    if e is not None:
        lines.append(
            f"Random starts: {len(e.success)} greedy episodes of the final actor from uniformly random "
            f"axes, angles up to {e.max_angle_deg:g}° and rates up to {e.max_rate:g} rad/s (seed {e.seed}), "
            "judged as the greedy evaluation above."
        )
    lines += [
        "",
        "| variant | ρ (critic vs truth) | gradient cosine | critic below truth by | "
        "random starts: success | runs ≥ 90 % |",
        "|---|---|---|---|---|---|",
    ]
    for variant, runs in result.runs.items():
        ts = [r.analysis.truth for r in runs if r.analysis.truth is not None]
        gs = [r.analysis.generalisation for r in runs if r.analysis.generalisation is not None]
        cos = [x.gradient.cosine for x in ts if x.gradient is not None]
        gap = [float(np.nanmean(x.truth - x.critic)) for x in ts]
        lines.append(
            f"| {variant} | {_stat([x.rank_correlation for x in ts], '.2f')} | {_stat(cos, '.2f')} | "
            f"{_stat(gap, '.3g')} | {_stat([g.success_rate for g in gs], '.0%')} | "
            f"{sum(g.success_rate >= 0.9 for g in gs)}/{len(gs)} |"
        )
    if truths:

        def agrees(run: StudyRun) -> bool:
            return run.analysis.truth is not None and run.analysis.truth.rank_correlation >= 0.7

        agree = [v for v, runs in result.runs.items() if all(agrees(r) for r in runs)]
        paper = [v for v in result.runs if v in PAPER_VARIANTS]
        misled = [v for v in paper if v not in agree]
        lines += [
            "",
            "Where the critic's view orders the policies as the truth does (ρ ≥ 0.7 on every seed): "
            + (", ".join(agree) or "no variant")
            + ". "
            + (
                f"For {', '.join(misled)}, the actor surface the paper reads its failure from is not the "
                "landscape of the cost the actor incurs: its shape is the critic's error, so a wedge or a "
                "valley there says how the critic misleads the actor, not what the true cost looks like."
                if misled
                else "The paper's variants' critics rank their policies as the truth does."
            ),
        ]
    return lines


def report(result: StudyResult) -> str:
    task = next(iter(result.runs.values()))[0].analysis.task  # all runs of a study share the task
    seeds = result.seeds
    lines = ["# rl-landscape study: ADHDP variants on spacecraft attitude control", ""]
    lines += [
        f"{len(result.runs)} variants × {len(seeds)} seed(s) ({', '.join(map(str, seeds))}), "
        f"{result.episodes} episodes × {result.steps} steps of {task.dt:g} s; training "
        f"{result.train_seconds:.0f} s, analysis {result.analysis_seconds:.0f} s.",
        "",
        "Values are mean ± spread over seeds ('–': none, e.g. the PC1 of an actor that never moved). 'Fails' "
        f"means the last episode terminated or ended more than {FAIL_ERROR_DEG:g}° from the target; "
        f"'saturates' means ≥ {SATURATION_SHARE:.0%} of the last episode's torque components at the "
        f"limit (|M| ≥ {task.saturation_threshold:.0%} of {task.max_torque:g} N·m, as recorded).",
        "",
    ]
    head = (
        "| variant | outcome (last episode) | torque saturation | final error [deg] | mean abs TD | "
        "actor PC1 var. | critic sharpness | critic anisotropy | actor sharpness | actor anisotropy |"
    )
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for variant, runs in result.runs.items():
        failed = sum(_failed(r) for r in runs)
        terminated = sum(bool(r.analysis.td_by_episode["terminated"][-1]) for r in runs)
        outcome = f"{failed}/{len(runs)} fail" + (f" ({terminated} terminated)" if terminated else "")
        lines.append(
            f"| {variant} | {outcome} | {_stat([_last(r, 'saturation_fraction') for r in runs], '.1%')} | "
            f"{_stat([_last(r, 'final_attitude_error_deg') for r in runs], '.1f')} | "
            f"{_stat([_last(r, 'mean_abs_td') for r in runs], '.3g')} | "
            f"{_stat(_actor_pc1(runs), '.1%')} | "
            f"{_stat(_index(runs, 'critic', 'sharpness'), '.3g')} | {_anisotropy(runs, 'critic')} | "
            f"{_stat(_index(runs, 'actor', 'sharpness'), '.3g')} | {_anisotropy(runs, 'actor')} |"
        )
    lines += [
        "",
        "TD in the recorded (scaled) units: a variant with cost scaling α_cost trains on c / α_cost. "
        "In the cost's own units, mean abs TD of the last episode: "
        + "; ".join(
            f"{variant} {_stat([_last(r, 'mean_abs_td') * r.analysis.cost_scale for r in runs], '.3g')}"
            for variant, runs in result.runs.items()
        )
        + ".",
    ]
    lines += _evaluation_lines(result)
    lines += _truth_lines(result)
    lines += _landscape_lines(result)
    lines += ["", "## Against the paper", ""]
    for variant, runs in result.runs.items():
        if variant not in PAPER_VARIANTS:  # ours (remedy): the paper has nothing to set it beside
            continue
        failed = sum(_failed(r) for r in runs)
        saturation = [_last(r, "saturation_fraction") for r in runs]
        saturating = sum(s >= SATURATION_SHARE for s in saturation)
        parts = [
            f"**{variant}**: the paper reports failure; we see {failed}/{len(runs)} runs fail "
            f"({_agreement(failed, len(runs))}).",
            f"Paper: torques saturate; we see saturation in {saturating}/{len(runs)} runs "
            f"({_stat(saturation, '.1%')}) — {_agreement(saturating, len(runs))}.",
        ]
        if variant in PAPER_ACTOR_PC1:
            paper, ours = PAPER_ACTOR_PC1[variant], [v for v in _actor_pc1(runs) if v is not None]
            if ours:
                close = abs(float(np.mean(ours)) - paper) <= PC1_TOLERANCE
                verdict = f"agrees (within {PC1_TOLERANCE * 100:g} percentage points)" if close else "differs"
            else:
                verdict = "cannot compare: the actor never moved"
            ours_text = _stat(_actor_pc1(runs), ".1%")
            parts.append(f"Paper: actor PC1 explains ~{paper:.0%}; we get {ours_text} — {verdict}.")
        lines += [" ".join(parts), ""]
    if "stabilized" in result.runs and "stabilized-tps" in result.runs:
        with_tps = _index(result.runs["stabilized-tps"], "critic", "sharpness")
        without = _index(result.runs["stabilized"], "critic", "sharpness")
        pairs = sum(w > t for w, t in zip(without, with_tps) if w is not None and t is not None)
        lines += [
            f"**TPS and critic sharpness**: the paper reports a sharper critic match-loss surface without "
            f"target-policy smoothing. Our critic sharpness: without TPS {_stat(without, '.3g')}, with TPS "
            f"{_stat(with_tps, '.3g')}; sharper without TPS in {pairs}/{len(with_tps)} seed pair(s) — "
            f"{_agreement(pairs, len(with_tps))}.",
            "",
        ]
    if len(seeds) > 1:
        lines += [
            f"With {len(seeds)} seeds, a finding counts as robust when every seed agrees (the counts above).",
            "",
        ]
    lines += [
        "Open `study.rrd` in the Rerun viewer for the figures: one tab per variant (last-episode "
        "quaternion, angular velocity and torque; critic match loss and actor loss landscapes; TD by "
        "episode; time–TD–actor PC1; state–TD) and a comparison tab.",
        "",
    ]
    return "\n".join(lines)
