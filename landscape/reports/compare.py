"""``landscape compare``'s report (OUT.md)."""

from __future__ import annotations

import numpy as np

from analysis.compare import Comparison, NetworkComparison
from analysis.interpolation import (
    NETWORKS,
)
from landscape.reports.analysis import fmt
from landscape.views.analysis import (
    height_transform,
)
from landscape.views.compare import TITLES

# --- report and arrays -----------------------------------------------------------------------------------


def _plane_lines(c: Comparison, net: NetworkComparison) -> list[str]:
    p, n = net.plane, len(net.run_index)
    counts = " + ".join(str(len(net.rows(r))) for r in range(len(c.labels)))
    if p.kind == "pca":
        how = (
            f"PCA of the {n} checkpoints of the {len(c.labels)} runs ({counts}), origin = the mean of the "
            "runs' final weights (mean-centred PCA: the directions do not depend on the origin)"
        )
    else:
        how = (
            f"the top two Hessian eigenvectors of {c.labels[0]}'s final checkpoint (its own loss), origin = "
            f"that checkpoint; the {n} checkpoints of the {len(c.labels)} runs ({counts}) projected onto it"
        )
    ratio = p.explained_variance_ratio
    finals = ", ".join(f"{c.labels[r]} {p.residuals[net.rows(r)[-1]]:.3f}" for r in range(len(c.labels)))
    return [
        f"- plane: {how}",
        f"- variance of all checkpoints along the directions: {ratio[0]:.1%}, {ratio[1]:.1%}",
        f"- off-plane residual ‖d − Pd‖/‖d‖ of each run's final checkpoint: {finals}",
        f"- grid {len(net.alphas)}×{len(net.betas)}, α ∈ ±{net.alphas[-1]:.4g}, β ∈ ±{net.betas[-1]:.4g} "
        f"(weight units; every trajectory's span × {1 + net.margin:.2f})",
    ]


def _network_lines(c: Comparison, net: NetworkComparison) -> list[str]:
    lines = [f"## {TITLES[net.network]}", "", f"- loss: {net.surfaces[0].loss}", *_plane_lines(c, net)]
    lines += [
        "",
        "| surface (whose data) | range on the grid | height shown as | final loss | at its projection |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r, surface in enumerate(net.surfaces):
        v, last = surface.values, net.rows(r)[-1]
        lines.append(
            f"| {c.labels[r]} | {fmt(np.nanmin(v))} … {fmt(np.nanmax(v))} (spread "
            f"{fmt(np.nanmax(v) - np.nanmin(v))}) | {height_transform(v)[1]} | "
            f"{fmt(surface.final_loss)} | {fmt(surface.plane_values[last])} |"
        )
    lines += [
        "",
        "Interpolation between final weights, L(t) of (1 − t) w_a + t w_b judged by both runs' data "
        "(½ (L_a + L_b), each on its own samples); barrier = max over t ∈ [0, 1] of L(t) − max(L(0), L(1)):",
        "",
        "| a → b | L(0) | L(1) | barrier | ‖w_b − w_a‖ |",
        "| --- | --- | --- | --- | --- |",
    ]
    for a, b, line in net.between:
        lines.append(
            f"| {c.labels[a]} → {c.labels[b]} | {fmt(line.loss_a)} | {fmt(line.loss_b)} | "
            f"{fmt(line.barrier)} | {fmt(line.distance)} |"
        )
    lines += [
        "",
        "Within each run, first → last checkpoint (its own data):",
        "",
        "| run | steps | L(first) | L(last) | barrier |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r, line in enumerate(net.within):
        lines.append(
            f"| {c.labels[r]} | {line.steps[0]}–{line.steps[1]} | {fmt(line.loss_a)} | {fmt(line.loss_b)} | "
            f"{fmt(line.barrier)} |"
        )
    return [*lines, ""]


def comparison_report(c: Comparison) -> str:
    """The comparison's report: the runs, then per network its plane, surfaces and barriers."""
    lines = [
        f"# Comparison of {len(c.labels)} runs",
        "",
        "One plane per network, shared by every run; each run's surface is its own loss on it (its own "
        "samples and TD targets; for the actor its probe states under its own final critic), and every "
        "run's trajectory is drawn on every surface.",
        "",
        "| run | recording | run id | critic match loss (final) | actor loss (final) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r, (label, path, run_id) in enumerate(zip(c.labels, c.paths, c.run_ids)):
        finals = [fmt(c.networks[n].surfaces[r].final_loss) for n in NETWORKS]
        lines.append(f"| {label} | `{path}` | `{run_id}` | {finals[0]} | {finals[1]} |")
    lines.append("")
    for network in NETWORKS:
        lines += _network_lines(c, c.networks[network])
    return "\n".join(lines)
