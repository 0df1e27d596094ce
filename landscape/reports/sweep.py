"""``sweep.md``: a row per configuration, the landscape indices as means with bootstrap intervals."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from landscape.sweep_file import Configuration, Sweep

#: Bootstrap resamples of each mean, and the fixed seed that makes the report reproducible.
BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED = 10_000, 0
#: (network, index, heading) of the report's columns.
COLUMNS = [
    ("critic", "sharpness", "critic sharpness"),
    ("critic", "anisotropy", "critic anisotropy"),
    ("critic", "basin_fraction", "critic basin"),
    ("actor", "sharpness", "actor sharpness"),
    ("actor", "anisotropy", "actor anisotropy"),
    ("actor", "basin_fraction", "actor basin"),
]


def bootstrap_ci(values, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and percentile bootstrap interval of the mean (resampling seeds with replacement)."""
    x = np.asarray(values, dtype=float)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = x[rng.integers(0, len(x), size=(BOOTSTRAP_RESAMPLES, len(x)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(x.mean()), float(lo), float(hi)


@dataclass(frozen=True)
class ConfigurationTrials:
    """A configuration and the manifest records of its trials, one per seed in the sweep's order (a
    trial the manifest lacks has a record with status ``missing``): the unit of sweep.md's rows and of
    sweep.rrd's tabs."""

    configuration: Configuration
    records: tuple[dict, ...]

    @property
    def finished(self) -> list[dict]:
        return [r for r in self.records if r.get("status") == "finished"]

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.records if r.get("status") == "failed"]

    @property
    def included(self) -> list[dict]:
        """The trials that finished without diverging (what sweep.rrd's means are over)."""
        return [r for r in self.finished if not r.get("diverged")]


def exclusion(record: dict) -> str | None:
    """Why a trial is left out of sweep.rrd's means (failed, diverged, not run), or None."""
    status = record.get("status")
    if status == "failed":
        return f"failed: {record.get('reason')}"
    if status != "finished":
        return f"{status}: not run to the end"
    if record.get("diverged"):
        return f"diverged: {record['diverged']}"
    return None


def by_configuration(sweep: Sweep, records: dict[str, dict]) -> list[ConfigurationTrials]:
    """The manifest's trial records grouped by configuration (a trial's config without its seed)."""
    return [
        ConfigurationTrials(
            c,
            tuple(
                records.get(f"{c.id}-seed{s}") or {"id": f"{c.id}-seed{s}", "seed": s, "status": "missing"}
                for s in c.seeds
            ),
        )
        for c in sweep.configurations
    ]


def _cell(values: list[float | None]) -> str:
    """``mean [lo, hi]`` over the seeds with a value; one value as it is; – for none."""
    x = [v for v in values if v is not None]
    if not x:
        return "–"
    if len(x) == 1:
        return f"{x[0]:.3g}"
    mean, lo, hi = bootstrap_ci(x)
    missing = f" (n={len(x)})" if len(x) < len(values) else ""
    return f"{mean:.3g} [{lo:.3g}, {hi:.3g}]{missing}"


def report(sweep: Sweep, records: dict[str, dict]) -> str:
    t = sweep.train
    a = sweep.analysis
    lines = [
        "# rl-landscape sweep",
        "",
        f"{len(sweep.configurations)} configurations, {len(sweep.trials)} trials; {t.episodes} episodes × "
        f"{t.steps} steps each; landscapes {a.resolution}×{a.resolution}, {a.samples} samples, "
        f"{a.probes} probes. Indices: mean over seeds [95 % percentile-bootstrap interval, "
        f"{BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}] of the seeds whose trial finished "
        "without diverging (as in sweep.rrd); "
        "anisotropy – where a surface is flat in a direction.",
        "",
        "| configuration | id | finished | diverged | failed | " + " | ".join(h for *_, h in COLUMNS) + " |",
        "|" + " --- |" * (5 + len(COLUMNS)),
    ]
    failures = []
    for group in by_configuration(sweep, records):
        c, runs, done, failed = group.configuration, group.records, group.finished, group.failed
        diverged = sum(bool(r.get("diverged")) for r in done)
        failures += [f"- `{r['id']}`: {r.get('reason')}" for r in failed]
        cells = [_cell([r["indices"][net][key] for r in group.included]) for net, key, _ in COLUMNS]
        lines.append(
            f"| {c.label} | `{c.id}` | {len(done)}/{len(runs)} | {diverged} | {len(failed)} | "
            + " | ".join(cells)
            + " |"
        )
    if failures:
        lines += ["", "## Failed trials", "", *failures]
    return "\n".join(lines) + "\n"
