"""The sweep file: what a ``landscape sweep`` trains and analyses, validated before anything starts.

A sweep file is TOML. Every key is optional except that there must be at least one configuration::

    # which ADHDP variants (agents.VARIANTS) each grid point starts from
    variants = ["basic", "target"]
    # seeds of every configuration: a list, or a string "0-7" / "0,2,5"
    seeds = [0, 1]

    [train]                 # training length of every trial (as `landscape train`)
    episodes = 100          # episodes per run (default 100)
    steps = 5000            # steps per episode (default 5000)
    weights_every = 100     # weight-vector stride (default: about 250 checkpoints per run, as the study)
    rrd = true              # also write each trial's own Rerun .rrd (default false: sweep.rrd has the views)

    [analysis]              # analysis of every trial (as `landscape analyze`)
    resolution = 41         # grid points per axis, odd
    samples = 4096          # recorded samples of the critic landscape
    probes = 1024           # probe states of the actor landscape

    [grid]                  # ADHDPConfig fields: a list is an axis of the cross product, a scalar is fixed
    critic_lr = [1e-3, 3e-3]
    actor_l2 = 0.1

    [[trial]]               # explicit configurations, added to those of variants × grid
    variant = "stabilized"  # required
    seeds = [0]             # optional: this configuration's own seeds (default: the top-level seeds)
    tau = 0.01              # any ADHDPConfig field, scalar values only

    [resources]
    cpus_per_trial = 1      # CPUs each Ray task declares (and the torch/OpenMP threads it uses)
    max_retries = 2         # Ray retries of a trial whose worker process died (SIGKILL, OOM kill)
    lockstep = 8            # at most this many trials per Ray task, trained in lockstep (1: one each)

A configuration is one variant with its overrides; a trial is one configuration with one seed. Its
id, ``<variant>-<hash>-seed<N>``, is stable: the hash covers the full configuration and the training
and analysis settings, so the same trial has the same id in every sweep file that contains it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import itertools
import json
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

from agents.config import VARIANTS, ADHDPConfig
from landscape.args import UsageError, grid_resolution, parse_seeds, training_length
from landscape.planner import checkpoint_stride

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover (tomli, its backport, is a dependency for Python < 3.11 only; imported by name
    # so tests/test_style.py, which resolves imports against installed distributions, skips it on 3.11+)
    tomllib = importlib.import_module("tomli")

#: ADHDPConfig fields a sweep may set (``name`` is the configuration's id, set by the sweep).
CONFIG_FIELDS = {f.name: f for f in dataclasses.fields(ADHDPConfig) if f.name != "name"}
_HINTS = typing.get_type_hints(ADHDPConfig)
TOP_KEYS = {"variants", "seeds", "train", "analysis", "grid", "trial", "resources"}
#: Trials one Ray task trains in lockstep at most, by default: the learner's agent-steps/s on one CPU
#: grow with K up to about here, not beyond (benchmarks/sweep_bench.py measures K = 1, 2, 4, 8).
LOCKSTEP = 8


@dataclass(frozen=True)
class TrainSettings:
    """How every trial trains (the keywords of :func:`agents.train.train_agents`)."""

    #: Episodes per run.
    episodes: int = 100
    #: Steps per episode.
    steps: int = 5000
    #: Weight vectors every this many steps (None: :func:`landscape.planner.checkpoint_stride`, as the
    #: study).
    weights_every: int | None = None
    #: Also write each trial's own Rerun .rrd (the viewer's copy of its MCAP; the sweep's views are
    #: in sweep.rrd).
    rrd: bool = False

    @property
    def stride(self) -> int:
        if self.weights_every is not None:
            return self.weights_every
        return checkpoint_stride(self.episodes, self.steps)


@dataclass(frozen=True)
class AnalysisSettings:
    """What the analysis of every trial computes (a subset of :class:`analysis.run.AnalysisOptions`)."""

    #: Grid points per axis of both landscapes (odd).
    resolution: int = 41
    #: Recorded samples of the critic landscape.
    samples: int = 4096
    #: Probe states of the actor landscape.
    probes: int = 1024


@dataclass(frozen=True)
class Resources:
    """What each trial asks of Ray."""

    #: CPUs each task (one trial, or a lockstep group of them) declares (and the torch / OpenMP
    #: threads it runs with).
    cpus_per_trial: int = 1
    #: Ray retries of a trial whose worker died (the trial runs at most 1 + max_retries times).
    max_retries: int = 2
    #: At most this many trials per Ray task, trained in one lockstep (1: one trial per task); fewer
    #: where the sweep has too few trials to keep every worker busy (``landscape.sweep.lockstep_size``).
    lockstep: int = LOCKSTEP


@dataclass(frozen=True)
class Configuration:
    """One variant with its overrides: the unit of the report (a row of sweep.md)."""

    variant: str
    #: The ADHDPConfig fields this configuration changes from its variant, in sorted order.
    overrides: tuple[tuple[str, object], ...]
    seeds: tuple[int, ...]
    #: ``<variant>-<hash>``, stable across sweep files (see the module docstring).
    id: str

    @property
    def config(self) -> ADHDPConfig:
        return VARIANTS[self.variant].replace(name=self.id, **dict(self.overrides))

    @property
    def label(self) -> str:
        """The variant and its overrides in words."""
        changes = ", ".join(f"{k}={v}" for k, v in self.overrides)
        return f"{self.variant} ({changes})" if changes else self.variant


@dataclass(frozen=True)
class Trial:
    """One configuration with one seed: one Ray task, one folder ``DIR/<id>/``."""

    configuration: Configuration
    seed: int

    @property
    def id(self) -> str:
        return f"{self.configuration.id}-seed{self.seed}"


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file."""

    configurations: tuple[Configuration, ...]
    train: TrainSettings
    analysis: AnalysisSettings
    resources: Resources
    #: sha256 of the canonical form of what the trials compute (configurations with their seeds,
    #: training and analysis settings): key order, formatting and [resources] do not matter.
    hash: str
    #: The canonical content, stored in the manifest.
    canonical: dict = field(compare=False)

    @property
    def trials(self) -> list[Trial]:
        return [Trial(c, s) for c in self.configurations for s in c.seeds]


def _type_name(kind) -> str:
    return getattr(kind, "__name__", str(kind))


def _check_value(key: str, name: str, value):
    """``value`` for ADHDPConfig field ``name`` converted to its type, or a UsageError naming ``key``."""
    kind = _HINTS[name]
    if typing.get_origin(kind) is typing.Literal:
        choices = typing.get_args(kind)
        if value not in choices:
            raise UsageError(f"{key}: must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif _is_tuple(name):  # e.g. state_scale: one value is a list of numbers
        ok = isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        )
        if not ok:
            raise UsageError(f"{key}: expected a list of numbers, got {value!r}")
        return tuple(float(v) for v in value)
    else:
        raise UsageError(f"{key}: {name} cannot be set in a sweep file (start from a variant that sets it)")
    if not ok:
        raise UsageError(f"{key}: expected {_type_name(kind)}, got {value!r}")
    return value


def _is_tuple(name: str) -> bool:
    """Is ADHDPConfig field ``name`` a tuple (possibly optional), whose one value is a TOML array?"""
    kind = _HINTS[name]
    return any(typing.get_origin(k) is tuple for k in (kind, *typing.get_args(kind)))


def _overrides(table: dict, where: str, allow_lists: bool) -> dict[str, object | list]:
    out = {}
    for name, value in table.items():
        key = f"{where}.{name}"
        if name not in CONFIG_FIELDS:
            raise UsageError(f"{key}: unknown ADHDPConfig field; choose from {', '.join(CONFIG_FIELDS)}")
        # a list is an axis of values; for a tuple field (one value is a list) a list of lists
        axis = isinstance(value, list) and (not _is_tuple(name) or all(isinstance(v, list) for v in value))
        if axis and _is_tuple(name) and not allow_lists:
            axis = False  # one value in a [[trial]]: _check_value says what is wrong with it
        if axis:
            if not allow_lists:
                raise UsageError(f"{key}: a [[trial]] sets one value (lists belong in [grid])")
            if not value:
                raise UsageError(f"{key}: empty list")
            if len(set(map(repr, value))) != len(value):
                raise UsageError(f"{key}: repeats a value")
            out[name] = [_check_value(key, name, v) for v in value]
        else:
            out[name] = _check_value(key, name, value)
    return out


def _settings(cls, table: object, where: str):
    """``cls`` (a dataclass of ints and bools) from a TOML table, every key and value checked."""
    if not isinstance(table, dict):
        raise UsageError(f"{where}: expected a table")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in table.items():
        key = f"{where}.{name}"
        if name not in hints:
            raise UsageError(f"{key}: unknown key; choose from {', '.join(hints)}")
        if hints[name] is bool:
            if not isinstance(value, bool):
                raise UsageError(f"{key}: expected true or false, got {value!r}")
        elif not isinstance(value, int) or isinstance(value, bool):
            raise UsageError(f"{key}: expected an integer, got {value!r}")
        elif value < (0 if name == "max_retries" else 1):
            raise UsageError(f"{key}: must be {'>= 0' if name == 'max_retries' else 'positive'}, got {value}")
        values[name] = value
    resolution = values.get("resolution")
    if where == "analysis" and resolution is not None and (resolution % 2 == 0 or resolution < 3):
        raise UsageError(f"{where}.resolution: must be odd and at least 3, got {resolution}")
    return cls(**values)


def _seeds(value: object, key: str) -> tuple[int, ...]:
    if isinstance(value, str):
        return tuple(parse_seeds(value))
    if isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not value or not all(type(s) is int for s in value):
        raise UsageError(f"{key}: expected a list of integers or a string like '0-7', got {value!r}")
    if any(s < 0 for s in value) or len(set(value)) != len(value):
        raise UsageError(f"{key}: seeds must be distinct and non-negative, got {value!r}")
    return tuple(value)


def _variant(value: object, key: str) -> str:
    if value not in VARIANTS:
        raise UsageError(f"{key}: unknown variant {value!r}; choose from {', '.join(VARIANTS)}")
    return value


def _digest(data: object) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _configuration(variant: str, overrides: dict, seeds: tuple[int, ...], key: str, settings: dict):
    items = tuple(sorted(overrides.items()))
    try:
        config = VARIANTS[variant].replace(**dict(items))
    except ValueError as exc:  # ADHDPConfig's own range checks
        raise UsageError(f"{key}: {exc}") from None
    digest = _digest({"config": config.replace(name="").to_dict(), **settings})[:8]
    return Configuration(variant, items, seeds, f"{variant}-{digest}")


def parse_sweep(data: dict) -> Sweep:
    """Validate a parsed sweep file; every problem is a :class:`UsageError` naming its key."""
    unknown = sorted(set(data) - TOP_KEYS)
    if unknown:
        raise UsageError(f"{unknown[0]}: unknown key; choose from {', '.join(sorted(TOP_KEYS))}")
    train = _settings(TrainSettings, data.get("train", {}), "train")
    episodes, steps = training_length(train.episodes, train.steps)
    train = dataclasses.replace(train, episodes=episodes, steps=steps)
    analysis = _settings(AnalysisSettings, data.get("analysis", {}), "analysis")
    analysis = dataclasses.replace(analysis, resolution=grid_resolution(analysis.resolution))
    resources = _settings(Resources, data.get("resources", {}), "resources")
    # What makes a run and its analysis what they are: part of every configuration's id.
    settings = {"train": dataclasses.asdict(train), "analysis": dataclasses.asdict(analysis)}
    seeds = _seeds(data.get("seeds", [0]), "seeds")
    variants = data.get("variants", [] if "trial" in data else None)
    if variants is None:
        raise UsageError("variants: missing (give variants, [[trial]] entries, or both)")
    if isinstance(variants, str):
        variants = [variants]
    if not isinstance(variants, list):
        raise UsageError(f"variants: expected a list of variant names, got {variants!r}")
    variants = [_variant(v, "variants") for v in variants]
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise UsageError("grid: expected a table")
    grid = _overrides(grid, "grid", allow_lists=True)
    axes = [[(k, v) for v in (vals if isinstance(vals, list) else [vals])] for k, vals in grid.items()]
    configurations = []
    for variant in variants:
        for point in itertools.product(*axes):
            configurations.append(_configuration(variant, dict(point), seeds, "grid", settings))
    trials = data.get("trial", [])
    if not isinstance(trials, list) or not all(isinstance(t, dict) for t in trials):
        raise UsageError("trial: expected [[trial]] tables")
    for i, table in enumerate(trials):
        where = f"trial[{i}]"
        table = dict(table)
        if "variant" not in table:
            raise UsageError(f"{where}.variant: missing")
        variant = _variant(table.pop("variant"), f"{where}.variant")
        own_seeds = _seeds(table.pop("seeds"), f"{where}.seeds") if "seeds" in table else seeds
        overrides = _overrides(table, where, allow_lists=False)
        configurations.append(_configuration(variant, overrides, own_seeds, where, settings))
    if not configurations:
        raise UsageError("variants: no configurations (give variants, [[trial]] entries, or both)")
    ids = [c.id for c in configurations]
    repeated = next((i for i in ids if ids.count(i) > 1), None)
    if repeated is not None:
        raise UsageError(f"trial: configuration {repeated} appears twice")
    # The hash covers what the trials compute, not the resources they run with (so a resumed sweep
    # may use other CPUs or retries).
    canonical = {
        "configurations": [
            {"id": c.id, "variant": c.variant, "overrides": dict(c.overrides), "seeds": list(c.seeds)}
            for c in configurations
        ],
        **settings,
    }
    return Sweep(tuple(configurations), train, analysis, resources, _digest(canonical), canonical)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; a missing or malformed file is a one-line UsageError too."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: not valid TOML: {exc}") from None
    try:
        return parse_sweep(data)
    except UsageError as exc:
        raise UsageError(f"{path}: {exc}") from None


__all__ = [
    "AnalysisSettings",
    "Configuration",
    "Resources",
    "Sweep",
    "TrainSettings",
    "Trial",
    "load_sweep",
    "parse_sweep",
]
