"""What a run's own ``.rrd`` shows first: plots grouped in rows, described by the producer.

telemetry knows no algorithm, so the producer (the trainer, a recorder for user agents) names the
groups in a :class:`RunViews` - which entities each plot draws, constant lines such as an actuator
limit, series names, and array fields written as named parts (e.g. a state's quaternion and angular
velocity, which differ in scale). Without one, :func:`default_views` groups by stream. Plain data:
the Rerun blueprint is built from it in :func:`telemetry.rerun_sink.blueprint`.

Entities are the ``.rrd``'s paths: ``<stream>/<field>``, ``<stream>/<field>/<part>`` for a field
split into parts, and ``vectors/<name>/norm``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from telemetry.sinks import RunSpec


@dataclass(frozen=True)
class Plot:
    """One time-series plot: its title, the entities it draws and constant horizontal lines
    (``(legend name, value)``, e.g. ``("+limit", 0.5)``), drawn over the whole run."""

    title: str
    entities: tuple[str, ...]
    lines: tuple[tuple[str, float], ...] = ()
    #: The x axis: the last ``window`` steps up to the time cursor (None: the whole run). A file opens
    #: with the cursor at its end, so e.g. an episode recorded last fills the plot.
    window: int | None = None


@dataclass(frozen=True)
class PlotRow:
    """A titled group of plots shown side by side."""

    title: str
    plots: tuple[Plot, ...]


@dataclass(frozen=True)
class RunViews:
    """The producer's layout of a run's ``.rrd``.

    Attributes:
        rows: the groups of plots, top to bottom, in the first tab. Fields no plot draws are shown
            in a second tab ("Other fields"), so nothing recorded is hidden.
        parts: ``"<stream>/<field>"`` of an array field → ``{part: (start, stop)}``: the field is
            written as one entity per part (``<stream>/<field>/<part>``, elements ``start:stop``)
            instead of one entity.
        names: entity → legend names of its series (one per element; default ``field[i]`` for an
            array, the field's name for a scalar).
    """

    rows: tuple[PlotRow, ...]
    parts: Mapping[str, Mapping[str, tuple[int, int]]] = field(default_factory=dict)
    names: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


@dataclass(frozen=True)
class Series:
    """One scalar entity the ``.rrd`` sink writes from a step stream: elements ``start:stop`` of a
    field (``0:1`` for a scalar field) and its legend names."""

    stream: str
    field: str
    start: int
    stop: int
    names: tuple[str, ...]
    array: bool  # written as one series per element (partitioned scalars)


LINES_ENTITY = "lines"


def lines_entity(plot: Plot) -> str:
    """Where a plot's constant lines are written: ``lines/<the plot's first entity>``."""
    return f"{LINES_ENTITY}/{plot.entities[0]}"


def norm_entity(name: str) -> str:
    return f"vectors/{name}/norm"


def views_of(run: RunSpec) -> RunViews:
    """The run's layout: the producer's, else :func:`default_views`."""
    return run.views if run.views is not None else default_views(run)


def step_series(run: RunSpec, views: RunViews) -> dict[str, Series]:
    """Entity → :class:`Series` of every step-stream entity the sink writes, in declaration order."""
    parts, names = views.parts, views.names
    series: dict[str, Series] = {}
    for stream, codec in run.step_codecs.items():
        for spec in codec.fields:
            entity = f"{stream}/{spec.name}"
            if not spec.shape:
                label = tuple(names.get(entity, (spec.name,)))
                series[entity] = Series(stream, spec.name, 0, 1, label, False)
                continue
            for part, (start, stop) in (parts.get(entity) or {"": (0, spec.width)}).items():
                path = f"{entity}/{part}" if part else entity
                default = tuple(f"{spec.name}[{i}]" for i in range(start, stop))
                series[path] = Series(stream, spec.name, start, stop, tuple(names.get(path, default)), True)
    return series


def norm_names(run: RunSpec, views: RunViews) -> dict[str, tuple[str, ...]]:
    """Entity → legend name of each vector norm (default ``‖name‖``)."""
    return {norm_entity(n): tuple(views.names.get(norm_entity(n), (f"‖{n}‖",))) for n in run.vector_dims}


def entities(run: RunSpec, views: RunViews) -> list[str]:
    """Every scalar entity of the run's ``.rrd`` a plot can draw: step series and vector norms."""
    return [*step_series(run, views), *(norm_entity(name) for name in run.vector_dims)]


def check_views(run: RunSpec, views: RunViews) -> None:
    """Raise ValueError (before any file exists) if the views name what the run does not record."""
    fields = {f"{s}/{spec.name}": spec for s, codec in run.step_codecs.items() for spec in codec.fields}
    for entity, parts in views.parts.items():
        spec = fields.get(entity)
        if spec is None or not spec.shape:
            raise ValueError(f"views: parts of {entity!r}, which is not an array field of a step stream")
        for part, (start, stop) in parts.items():
            if not part.isidentifier() or not 0 <= start < stop <= spec.width:
                raise ValueError(
                    f"views: part {part!r} of {entity!r} needs a name and 0 <= start < stop <= {spec.width}"
                )
    known = entities(run, views)
    lined: set[str] = set()
    for plot in (p for row in views.rows for p in row.plots):
        unknown = [e for e in plot.entities if e not in known]
        if unknown or not plot.entities:
            raise ValueError(
                f"views: plot {plot.title!r} draws {unknown or 'nothing'}, not in the run: {known}"
            )
        if plot.lines and lines_entity(plot) in lined:
            raise ValueError(f"views: two plots with lines start with {plot.entities[0]!r}")
        lined.add(lines_entity(plot) if plot.lines else "")
    series = step_series(run, views)
    for entity, labels in views.names.items():
        if entity not in known:
            raise ValueError(f"views: names for {entity!r}, not in the run: {known}")
        width = series[entity].stop - series[entity].start if entity in series else 1
        if len(labels) != width:
            raise ValueError(f"views: {len(labels)} names for {entity!r}, which has {width} series")


def default_views(run: RunSpec) -> RunViews:
    """A layout that knows nothing of the run: one row per step stream (a plot per field, arrays as
    one plot of their elements) and the norms of all vectors together."""
    rows = [
        PlotRow(stream, tuple(Plot(spec.name, (f"{stream}/{spec.name}",)) for spec in codec.fields))
        for stream, codec in run.step_codecs.items()
    ]
    if run.vector_dims:
        norms = tuple(norm_entity(name) for name in run.vector_dims)
        rows.append(PlotRow("Vectors", (Plot("Vector norms ‖v‖", norms),)))
    return RunViews(tuple(rows))


def unplotted(run: RunSpec, views: RunViews) -> list[str]:
    """The run's entities that no plot of ``views`` draws, in declaration order."""
    drawn = {e for row in views.rows for p in row.plots for e in p.entities}
    return [e for e in entities(run, views) if e not in drawn]


__all__ = [
    "LINES_ENTITY",
    "Plot",
    "PlotRow",
    "RunViews",
    "Series",
    "check_views",
    "default_views",
    "entities",
    "lines_entity",
    "norm_entity",
    "norm_names",
    "step_series",
    "unplotted",
    "views_of",
]
