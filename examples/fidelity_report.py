"""Which reading of the paper reproduces which of its findings: a table from a finished sweep of
``examples/fidelity.toml``, read from each trial's analysis (.npz) and the manifest.

    landscape sweep examples/fidelity.toml --out runs/fidelity
    python examples/fidelity_report.py examples/fidelity.toml runs/fidelity > runs/fidelity/fidelity.md

Per configuration, over its seeds: how many runs fail (the last training episode terminated or ended
more than 5° off, the study's rule), how many saturate (≥ 50 % of the last episode's torque
components at the limit), the greedy evaluation's successes, the actor's PC1 share of variance
(the paper: ~86 % for its stabilised variant with TPS), and the landscape indices with 95 % bootstrap
intervals over seeds. The paper's findings it is set against: every variant fails; torques saturate;
the actor's weight trajectory is nearly one-dimensional.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from landscape.reports.study import FAIL_ERROR_DEG, SATURATION_SHARE
from landscape.reports.sweep import BOOTSTRAP_RESAMPLES, bootstrap_ci, by_configuration
from landscape.sweep_file import Sweep, load_sweep


def _interval(values: list[float]) -> str:
    x = [v for v in values if v is not None and np.isfinite(v)]
    if not x:
        return "–"
    if len(x) == 1:
        return f"{x[0]:.3g}"
    mean, lo, hi = bootstrap_ci(x)
    return f"{mean:.3g} [{lo:.3g}, {hi:.3g}]" + (f" (n={len(x)})" if len(x) < len(values) else "")


def _run(out: Path, record: dict) -> dict | None:
    """One finished trial's outcome and indices (None when it did not finish)."""
    if record.get("status") != "finished":
        return None
    with np.load(out / record["id"] / "run.analysis.npz") as z:
        error_deg = float(z["td_by_episode_final_attitude_error_deg"][-1])
        terminated = bool(z["td_by_episode_terminated"][-1])
        return dict(
            fails=terminated or error_deg > FAIL_ERROR_DEG,
            terminated=terminated,
            saturation=float(z["td_by_episode_saturation_fraction"][-1]),
            success=bool(z["evaluation_success"]) if "evaluation_success" in z.files else False,
            pc1=None if bool(z["actor_td_frozen"]) else float(z["actor_td_explained_variance"]),
            **{f"{net}_{k}": record["indices"][net][k] for net in ("critic", "actor")
               for k in ("sharpness", "anisotropy", "basin_fraction")},
        )  # fmt: skip


def fidelity_table(sweep: Sweep, out: Path, records: dict) -> str:
    head = (
        "| configuration | runs | fail | saturate | greedy successes | actor PC1 | critic sharpness | "
        "critic anisotropy | actor anisotropy | actor basin |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for group in by_configuration(sweep, records):
        runs = [r for r in (_run(out, rec) for rec in group.records) if r is not None]
        if not runs:
            lines.append(f"| {group.configuration.label} | 0 | | | | | | | | |")
            continue
        n = len(runs)
        saturating = sum(r["saturation"] >= SATURATION_SHARE for r in runs)
        lines.append(
            f"| {group.configuration.label} | {n} | {sum(r['fails'] for r in runs)}/{n} "
            f"({sum(r['terminated'] for r in runs)} terminated) | {saturating}/{n} "
            f"({_interval([r['saturation'] for r in runs])}) | {sum(r['success'] for r in runs)}/{n} | "
            f"{_interval([r['pc1'] for r in runs])} | {_interval([r['critic_sharpness'] for r in runs])} | "
            f"{_interval([r['critic_anisotropy'] for r in runs])} | "
            f"{_interval([r['actor_anisotropy'] for r in runs])} | "
            f"{_interval([r['actor_basin_fraction'] for r in runs])} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep_file", type=Path, help="the sweep file (examples/fidelity.toml)")
    parser.add_argument("sweep_dir", type=Path, help="the folder `landscape sweep` wrote it to")
    args = parser.parse_args()
    manifest = json.loads((args.sweep_dir / "manifest.json").read_text())
    sweep = load_sweep(args.sweep_file)
    print(
        f"Over seeds: mean [95 % bootstrap interval, {BOOTSTRAP_RESAMPLES} resamples]. 'fail': the last "
        f"training episode terminated or ended > {FAIL_ERROR_DEG:g}° off; 'saturate': ≥ "
        f"{SATURATION_SHARE:.0%} of its torque components at the limit.\n"
    )
    print(fidelity_table(sweep, args.sweep_dir, manifest["trials"]))


if __name__ == "__main__":
    main()
