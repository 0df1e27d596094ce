"""sweep.rrd from synthetic trial records and files: its numbers against numpy, and the Rerun CLI's verify."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from landscape.reports.sweep import COLUMNS, by_configuration, report
from landscape.sweep_file import parse_sweep
from landscape.views.sweep import SWEEP_RRD, write_sweep_rrd

rr = pytest.importorskip("rerun")

EPISODES = 12
#: 2 variants × 2 critic learning rates × 4 seeds (with 3, a percentile-bootstrap interval is the
#: seeds' range: all three resamples equal the smallest seed more often than 2.5 % of the time).
SWEEP = {
    "variants": ["basic", "target"],
    "seeds": [0, 1, 2, 3],
    "train": {"episodes": EPISODES, "steps": 10},
    "grid": {"critic_lr": [1e-3, 3e-3]},
}


def _curve(k: int, seed: int) -> np.ndarray:
    """A known, distinct mean |TD| per episode for configuration ``k`` and ``seed``."""
    e = np.arange(EPISODES)
    return (k + 1) * 10.0 ** (-e / 6) * (1 + 0.3 * seed + 0.2 * seed**2) + 0.01 * seed


def _indices(k: int, seed: int) -> dict:
    """Known indices; the actor's anisotropy of seed 2 is flat (None), as a flat surface gives."""
    values = {"critic": {}, "actor": {}}
    for j, (net, key, _) in enumerate(COLUMNS):
        values[net][key] = (k + 1) * (j + 1) * (1 + 0.25 * seed + 0.1 * seed**2)
    if seed == 2:
        values["actor"]["anisotropy"] = None
    return values


#: (configuration, seed) of the trial that diverged, the one that failed (no files), and the one with
#: an MCAP but no analysis .npz (its curve is read from the recording).
DIVERGED, FAILED, MCAP_ONLY = (1, 1), (2, 0), (3, 2)


def _train(mcap: Path) -> None:
    """A real recording of :data:`EPISODES` short episodes (a few seconds)."""
    from agents.config import VARIANTS
    from agents.train import AgentSpec, train_agents

    agent = AgentSpec(VARIANTS["target"], 0, mcap)
    train_agents([agent], episodes=EPISODES, steps=20, weights_every=10, rrd=False, progress=False)


def _recorded_curve(mcap: Path) -> np.ndarray:
    """Mean |TD| per episode as the trainer recorded it (the ``episodes`` stream)."""
    from telemetry import open_recording

    with open_recording(mcap, salvage=False) as recording:
        return np.array(recording.scalars("episodes")["mean_abs_td"], dtype=float)


def make_sweep(out: Path, train: bool = True):
    """A sweep's manifest records and trial folders: every trial finished with an analysis .npz
    holding :func:`_curve`, except :data:`DIVERGED`, :data:`FAILED` and :data:`MCAP_ONLY` (trained
    here, unless not ``train``: then it has no files)."""
    sweep = parse_sweep(SWEEP)
    records = {}
    for k, c in enumerate(sweep.configurations):
        for seed in c.seeds:
            trial_id = f"{c.id}-seed{seed}"
            record = {"id": trial_id, "configuration": c.id, "seed": seed, "status": "finished"}
            record |= {"diverged": None, "indices": _indices(k, seed)}
            if (k, seed) == DIVERGED:
                record["diverged"] = "critic loss not finite"
            if (k, seed) == FAILED:
                record = {"id": trial_id, "seed": seed, "status": "failed", "reason": "RuntimeError: boom"}
            elif (k, seed) == MCAP_ONLY:
                (out / trial_id).mkdir(parents=True)
                if train:
                    _train(out / trial_id / "run.mcap")
            else:
                (out / trial_id).mkdir(parents=True)
                np.savez(
                    out / trial_id / "run.analysis.npz",
                    td_by_episode_episode=np.arange(EPISODES),
                    td_by_episode_mean_abs_td=_curve(k, seed),
                )
            records[trial_id] = record
    return sweep, records


def bootstrap(x: np.ndarray) -> tuple[float, float, float]:
    """The report's interval, computed here on its own: 10,000 resamples of the seeds with numpy's
    generator seeded 0, the 2.5 % and 97.5 % quantiles of their means."""
    x = np.asarray(x, float)
    idx = np.random.default_rng(0).integers(0, len(x), size=(10_000, len(x)))
    means = x[idx].mean(axis=1)
    return float(x.mean()), *map(float, np.quantile(means, [0.025, 0.975]))


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    sweep, records = make_sweep(out)
    strict = rr.strict_mode()
    rr.set_strict_mode(True)  # a logging mistake raises instead of warning
    try:
        views = write_sweep_rrd(out / SWEEP_RRD, sweep, records, out, markdown=report(sweep, records))
    finally:
        rr.set_strict_mode(strict)
    return sweep, records, out, views


def _store(rrd: Path):
    return rr.chunk.RrdReader(str(rrd)).store()


def _series(rrd: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(episode, value) of a scalar series in a .rrd."""
    chunks = list(_store(rrd).stream().filter(content=entity, is_static=False))
    assert chunks, entity
    batches = [c.to_record_batch() for c in chunks]
    episodes = np.concatenate([b.column("episode").to_numpy() for b in batches])
    values = np.concatenate([np.array(b.column("Scalars:scalars").to_pylist()).ravel() for b in batches])
    return episodes, values


def _static(rrd: Path, entity: str, column: str) -> list:
    chunks = _store(rrd).stream().filter(content=entity, is_static=True)
    return [v for c in chunks for row in c.to_record_batch().column(column).to_pylist() for v in row]


def test_sweep_rrd_passes_rerun_verify_and_is_written_whole(swept):
    *_, out, _ = swept
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(out / SWEEP_RRD)], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stderr
    assert not list(out.glob("*.partial"))  # the temporary file was renamed


def _expected_curve(out: Path, k: int, c, seed: int) -> np.ndarray:
    if (k, seed) == MCAP_ONLY:
        return _recorded_curve(out / f"{c.id}-seed{seed}" / "run.mcap")
    return _curve(k, seed)


def test_td_band_is_the_mean_and_bootstrap_interval_over_the_trials_that_finished_without_diverging(swept):
    sweep, _, out, _ = swept
    for k, c in enumerate(sweep.configurations):
        seeds = [s for s in c.seeds if (k, s) not in (DIVERGED, FAILED)]  # left out of the means
        stack = np.stack([_expected_curve(out, k, c, s) for s in seeds])
        expected = np.array([bootstrap(stack[:, e]) for e in range(EPISODES)])
        for j, name in enumerate(("mean", "ci_low", "ci_high")):
            episodes, values = _series(out / SWEEP_RRD, f"/comparison/td_by_episode/{c.id}/{name}")
            np.testing.assert_array_equal(episodes, np.arange(EPISODES))
            np.testing.assert_allclose(values, expected[:, j], rtol=1e-12, err_msg=f"{c.id} {name}")
        np.testing.assert_allclose(expected[:, 0], stack.mean(axis=0), rtol=1e-12)
        # every seed's own curve in the configuration's tab, the excluded ones too (where readable)
        for s in c.seeds:
            entity = f"/configurations/{c.id}/td_by_episode/seed{s}"
            if (k, s) == FAILED:  # no files: no curve
                assert not list(_store(out / SWEEP_RRD).stream().filter(content=entity))
                continue
            _, values = _series(out / SWEEP_RRD, entity)
            np.testing.assert_array_equal(values, _expected_curve(out, k, c, s))


def test_index_bars_are_the_mean_and_interval_of_each_configuration_labelled_by_its_name(swept):
    sweep, _, out, views = swept
    names = [v.name for v in views]
    assert names == [
        "basic, critic_lr=0.001",
        "basic, critic_lr=0.003",
        "target, critic_lr=0.001",
        "target, critic_lr=0.003",
    ]
    for net, key, heading in COLUMNS:
        entity = f"/comparison/indices/{net}_{key}"
        ticks = _static(out / SWEEP_RRD, f"{entity}/axes/x_ticks", "Points2D:labels")
        assert [t.replace("\n", ", ") for t in ticks] == names  # a name's parts in lines
        assert _static(out / SWEEP_RRD, f"{entity}/axes/names", "Points2D:labels") == [heading]
        data = {
            col: _static(out / SWEEP_RRD, f"{entity}/data", col) for col in ("mean", "ci_low", "ci_high", "n")
        }
        for k, c in enumerate(sweep.configurations):
            seeds = [s for s in c.seeds if (k, s) not in (DIVERGED, FAILED)]
            values = [v for s in seeds if (v := _indices(k, s)[net][key]) is not None]
            mean, lo, hi = bootstrap(values)
            assert data["n"][k] == len(values)
            np.testing.assert_allclose(
                [data["mean"][k], data["ci_low"][k], data["ci_high"][k]], [mean, lo, hi], rtol=1e-12
            )
            assert lo < mean < hi or len(values) == 1


def test_left_out_trials_are_named_in_the_tabs_and_every_configuration_has_its_tab(swept):
    sweep, records, out, _ = swept
    rrd = out / SWEEP_RRD
    notes = _static(rrd, "/comparison/notes", "TextDocument:text")[0]
    groups = by_configuration(sweep, records)
    diverged = groups[DIVERGED[0]].records[DIVERGED[1]]["id"]
    failed = groups[FAILED[0]].records[FAILED[1]]["id"]
    assert f"`{diverged}`: diverged: critic loss not finite" in notes
    assert f"`{failed}`: failed: RuntimeError: boom" in notes
    tab = _static(rrd, f"/configurations/{groups[1].configuration.id}/notes", "TextDocument:text")[0]
    assert "Means over 3 of 4 seeds" in tab and "diverged: critic loss not finite" in tab
    legend = _static(
        rrd, f"/configurations/{groups[1].configuration.id}/td_plot/axes/legend", "Points2D:labels"
    )
    assert legend == ["seed 0", "seed 1 (diverged)", "seed 2", "seed 3"]
    failed_tab = groups[FAILED[0]].configuration.id
    legend = _static(rrd, f"/configurations/{failed_tab}/td_plot/axes/legend", "Points2D:labels")
    assert legend == ["seed 0 (failed)", "seed 1", "seed 2", "seed 3"]
    mcap_tab = _static(
        rrd, f"/configurations/{groups[MCAP_ONLY[0]].configuration.id}/notes", "TextDocument:text"
    )
    assert f"| {MCAP_ONLY[1]} | finished | MCAP |" in mcap_tab[0]
    assert _static(rrd, "/report", "TextDocument:text")[0] == report(sweep, records)
    reader = rr.chunk.RrdReader(str(rrd))
    column = "ContainerBlueprint:display_name"
    names = {
        n
        for c in reader.store(store=reader.blueprints()[0]).stream()
        if column in (b := c.to_record_batch()).schema.names
        for row in b.column(column).to_pylist()
        for n in row or []
    }
    assert {"comparison", "basic, critic_lr=0.001", "target, critic_lr=0.003"} <= names


def test_a_rewrite_replaces_the_file_and_a_failed_write_leaves_the_old_one(swept, monkeypatch):
    sweep, records, out, _ = swept
    rrd = out / SWEEP_RRD
    before = rrd.read_bytes()
    import landscape.views.sweep as views

    def boom(*_):
        raise RuntimeError("killed mid-write")

    monkeypatch.setattr(views, "log_comparison", boom)
    with pytest.raises(RuntimeError):
        write_sweep_rrd(rrd, sweep, records, out)
    assert rrd.read_bytes() == before and not list(out.glob("*.partial"))
