"""The one 2-D plotting kit of the application's Rerun views.

Rerun's stock views serve where they can: ``TimeSeriesView`` for series against the timeline the
viewer is on (a run's last-episode traces, its indices along training, ``landscape compare``'s
interpolation curves). The plots here need what the stock views lack: a log axis, a filled band,
bars named by category with intervals and dots (``BarChartView`` has one colour and numbered bars),
and plots that show whichever timeline the viewer is on. They are static 2-D views drawn from lines,
points, text and images:

* :class:`Axes2D` and :func:`log_axes`: a frame with ticked, named axes, linear or log10 in y;
* :class:`LinePlot` and :func:`log_line_plot`: lines with filled bands behind them, a legend;
* :class:`BarPlot` and :func:`log_bar_plot`: one bar per category (:func:`log_bar`), its interval
  as a whisker, its value over it, dots (e.g. seeds) on it, its name under it;
* :func:`log_legend`: coloured names;
* :class:`Comparison`, :func:`log_comparison` and :func:`comparison_view`: a tab comparing variants
  (the study) or configurations or seeds (a sweep): mean |TD| by episode and bars.

Text in a 2-D view keeps its pixel size while the plot scales with the view, so the layout is made
for the viewer's default window (:data:`WINDOW`): :class:`Box` is what a view gets of it,
:func:`text_size` what a label takes, and :class:`Layout` places a plot's frame in its box with every
label sized by its text (wrapped, staggered or keyed where it would not fit), so that no two run into
each other there or in a larger window. A plot's frame is [0, width] x [-1, 0] in view units (one
unit: the frame's height; view y points down), data mapped into it by :meth:`Axes2D.to_view`. Every
array handed to Rerun is a fresh copy (Rerun does not copy numpy buffers).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

# --- the viewer's default window and its text --------------------------------------------------------

#: The window the layout is made for (pixels; the viewer draws a pixel per point).
WINDOW = (1600, 1000)
#: A tab's area in that window (under the menu and tab bars, over the collapsed time panel), the
#: separator between two views, and a view's title bar.
_TAB_TOP, _TAB_BOTTOM = 66, 970
_SEPARATOR, _VIEW_TITLE = 1.0, 27.0

#: A label's character widths in pixels (the viewer's font, measured), others :data:`_CHAR_PX`; the
#: box around a label's text (its background) is this much wider and taller, a line this tall.
_CHAR_WIDTHS = {
    **dict.fromkeys("ijlI'", 3.3),
    **dict.fromkeys(" .,:;!·", 3.6),
    **dict.fromkeys("ftr()[]{}/|", 4.7),
    **dict.fromkeys('-_^°1*"', 6.3),
    **dict.fromkeys("sxzkJvcyaL?", 7.2),
    **dict.fromkeys("ABKRSTXYVPZ#&=+±<>~", 8.5),
    **dict.fromkeys("CDGHUNOQwm%", 10.3),
    **dict.fromkeys("MW→", 12.0),
}
_CHAR_PX = 8.0  # digits, most lower-case letters, anything not measured
_BOX_X, _BOX_Y, LINE_PX = 12.0, 8.0, 15.0
#: Pixels between two labels side by side, and between two rows of text.
GAP, ROW_GAP = 8.0, 3.0


def text_size(text: str) -> tuple[float, float]:
    """The pixels (width, height) a label of ``text`` (lines split at newlines) takes in the viewer."""
    lines = text.split("\n")
    width = max(sum(_CHAR_WIDTHS.get(c, _CHAR_PX) for c in line) for line in lines)
    return width + _BOX_X, LINE_PX * len(lines) + _BOX_Y


LABEL_HEIGHT = text_size("x")[1]

#: Where a label may break, best first: at ", " and " (" (the break takes the space, and the comma),
#: at spaces, after a "-", and within a word after "_" or "=" (these kept at the line's end).
_BREAKS = (
    re.compile(r"(, | (?=\())"),
    re.compile(r"( )"),
    re.compile(r"((?<=-)(?=.))"),
    re.compile(r"((?<=[_=])(?=.))"),
)


def wrap(text: str, width: float, within_words: bool = True) -> str | None:
    """``text`` in lines of at most ``width`` pixels, broken where it breaks best (not within words
    unless ``within_words``; None if a part between two break points is still wider)."""
    if text_size(text)[0] <= width:
        return text
    for breaks in _BREAKS[: 4 if within_words else 3]:
        pieces = breaks.split(text)
        if len(pieces) == 1:
            continue
        lines = [pieces[0]]
        for sep, part in zip(pieces[1::2], pieces[2::2]):
            joined = lines[-1] + sep + part
            if text_size(joined)[0] <= width:
                lines[-1] = joined
            else:
                lines.append(part)
        wrapped = [wrap(line, width, within_words) for line in lines]  # each shorter than ``text``
        return None if None in wrapped else "\n".join(wrapped)
    return None


# --- where views are in the window -------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """The pixels of a view's content (under its title bar) in the default window."""

    width: float
    height: float


def split(total: float, shares: Sequence[float]) -> list[float]:
    """The lengths of a container's children, ``total`` pixels shared in proportion to ``shares``."""
    room = total - _SEPARATOR * (len(shares) - 1)
    return [room * s / sum(shares) for s in shares]


def tab_boxes(row_shares: Sequence[float], column_shares: Sequence[Sequence[float]]) -> list[list[Box]]:
    """The boxes of the views of a tab that is a column of rows (``row_shares``), each a row of views
    (its ``column_shares``)."""
    heights = split(_TAB_BOTTOM - _TAB_TOP, row_shares)
    return [
        [Box(w, h - _VIEW_TITLE) for w in split(WINDOW[0], columns)]
        for h, columns in zip(heights, column_shares)
    ]


def rows_of(items: Sequence, most: int) -> list[list]:
    """``items`` in rows of at most ``most``, as even as can be (5 in rows of 3: 3 and 2)."""
    rows = -(-len(items) // most)
    per_row = -(-len(items) // rows) if rows else most
    return [list(items[i : i + per_row]) for i in range(0, len(items), per_row)]


# --- a plot's frame in its view ----------------------------------------------------------------------

#: Pixels around the frame: the y tick labels (up to 7 characters) and tick marks on the left, the y axis
#: name (and a legend that fits beside it) over it clear of the top tick's label, half an x tick label
#: on the right.
LEFT, TOP, RIGHT = 72.0, 1.5 * LABEL_HEIGHT + 3 * ROW_GAP, 24.0
#: Tick marks' length; the x tick labels hang this far below the axis.
_TICK, _X_TICKS_AT = 5.0, 8.0
#: The least frame height in pixels (a box too small for its text still gets a frame).
_MIN_FRAME = 40.0


@dataclass(frozen=True)
class Layout:
    """A plot's frame in its box: ``below`` pixels under it (tick labels, axis name, legend rows, or a
    bar plot's names), :data:`TOP` over it, :data:`LEFT` and :data:`RIGHT` beside it, the frame as
    large as the rest of the box. ``legend_on_top``: the legend beside the y axis name, over the
    frame; else its entries in ``legend_rows`` (their indices) under the axis name."""

    box: Box
    below: float
    x_ticks_height: float = LABEL_HEIGHT
    legend_on_top: bool = True
    legend_rows: tuple[tuple[int, ...], ...] = ()
    x_name: bool = True

    @property
    def px(self) -> float:
        """Pixels per view unit (the frame's height) in the default window."""
        return max(self.box.height - TOP - self.below, _MIN_FRAME)

    @property
    def width(self) -> float:
        """The frame's width in view units."""
        return max((self.box.width - LEFT - RIGHT) / self.px, 0.5)

    def units(self, pixels: float) -> float:
        return pixels / self.px

    @property
    def legend_at(self) -> float:
        """Pixels under the frame where the legend's rows begin."""
        return _X_TICKS_AT + self.x_ticks_height + ROW_GAP + (LABEL_HEIGHT + ROW_GAP) * self.x_name

    def bounds(self) -> rrb.VisualBounds2D:
        u = self.units
        return rrb.VisualBounds2D(
            x_range=(-u(LEFT), self.width + u(RIGHT)), y_range=(-1 - u(TOP), u(self.below))
        )


def legend_plan(box: Box, y_name: str, names: Sequence[str]) -> tuple[bool, tuple[tuple[int, ...], ...]]:
    """Where a legend of ``names`` goes: beside the y axis name over the frame if it fits there, else
    in rows under the x axis name, each as many entries as fit the box's width (by their text)."""
    widths = [text_size(n)[0] for n in names]
    beside = text_size(y_name)[0] + 2 * GAP + sum(widths) + GAP * max(len(widths) - 1, 0)
    if beside <= box.width - 4:
        return True, ()
    rows: list[list[int]] = [[]]
    used = 0.0
    for i, w in enumerate(widths):
        if rows[-1] and used + GAP + w > box.width - 4:
            rows.append([])
            used = 0.0
        used += (GAP if rows[-1] else 0.0) + w
        rows[-1].append(i)
    return False, tuple(tuple(r) for r in rows)


def plot_layout(
    box: Box,
    y_name: str,
    legend: Sequence[str] = (),
    x_name: bool = True,
    x_ticks_height: float = LABEL_HEIGHT,
) -> Layout:
    """The layout of a plot in ``box`` with a y axis named ``y_name``, a legend of ``legend`` (names),
    an x axis name (``x_name``) under x tick labels ``x_ticks_height`` pixels tall."""
    on_top, rows = legend_plan(box, y_name, legend) if legend else (True, ())
    below = _X_TICKS_AT + x_ticks_height + ROW_GAP
    below += (LABEL_HEIGHT + ROW_GAP) * (bool(x_name) + len(rows))
    return Layout(box, below, x_ticks_height, on_top, rows, bool(x_name))


def plot_view(origin: str, name: str, layout: Layout) -> rrb.Spatial2DView:
    """A 2-D view of a plot, framed on it and its text."""
    return rrb.Spatial2DView(origin=origin, name=name, visual_bounds=layout.bounds())


# --- axes --------------------------------------------------------------------------------------------

AXIS_GREY = [150, 150, 150]
TEXT_GREY = [220, 220, 220]
#: The most ticks on a y axis (fewer where their labels would not fit).
_TICKS = 5


@dataclass(frozen=True)
class Axes2D:
    """The axes of a 2-D plot: the data ranges shown, their names, whether y is log10, the frame's
    layout and, for categories (bars), explicit x ticks as (position, label) with each label's drop
    (pixels further down, for staggered labels)."""

    x_range: tuple[float, float]
    y_range: tuple[float, float]  # in log10 units when log_y
    x_name: str
    y_name: str
    layout: Layout
    log_y: bool = False
    x_ticks: tuple[tuple[float, str], ...] | None = None
    x_tick_drops: tuple[float, ...] = ()
    x_integer: bool = False  # x counts something (episodes): whole-number ticks

    @property
    def width(self) -> float:
        return self.layout.width

    def to_view(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N, 2) float32 view positions of data points (y already log10 when ``log_y``)."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        vx = (np.asarray(x, float) - x0) / ((x1 - x0) or 1.0) * self.width
        vy = -(np.asarray(y, float) - y0) / ((y1 - y0) or 1.0)
        return np.stack([vx, vy], axis=1).astype(np.float32)

    def y_view(self, y: np.ndarray) -> np.ndarray:
        """View y of data values (log10 taken here when ``log_y``; a value not above 0 there: NaN)."""
        y = np.asarray(y, float)
        if self.log_y:
            y = np.log10(np.where(y > 0, y, np.nan))
        return self.to_view(np.zeros(len(y)), y)[:, 1]


def nice_ticks(lo: float, hi: float, most: int, fits=lambda ticks: True, integer: bool = False) -> np.ndarray:
    """Round values within [lo, hi] (steps of 1, 2 or 5 x 10^k; whole numbers if ``integer``): the
    finest such that they are at most ``most`` and ``fits`` them (e.g. their labels have room), else
    the first of the coarsest (one tick, where no two have room)."""
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        return np.array([lo]) if np.isfinite(lo) else np.zeros(0)
    ticks = np.array([lo])
    first = int(np.floor(np.log10((hi - lo) / 100)))
    for step in (m * 10.0**e for e in range(first, first + 4) for m in (1, 2, 5)):
        if integer and step < 1:
            continue
        candidate = np.arange(np.ceil(lo / step) * step, hi + step * 1e-9, step)
        candidate = np.where(np.abs(candidate) < step * 1e-9, 0.0, candidate)
        if len(candidate) < 2:
            break
        ticks = candidate
        if len(ticks) <= most and fits(ticks):
            return ticks
    return ticks[:1]


def tick_text(value: float, log_y: bool = False) -> str:
    """A tick's label (a round value): as it is from 0.001 to 99999, else with a short exponent
    (``1e-4``, ``2.5e5``); a decade on a log axis."""
    if log_y:
        k = round(value)
        return f"{10.0**k:g}" if -3 <= k <= 3 else f"1e{k}"
    if value != 0 and not 1e-3 <= abs(value) < 1e5:
        mantissa, exponent = f"{value:.2e}".split("e")
        return f"{float(mantissa):g}e{int(exponent)}"
    return f"{value:.6g}"


def data_range(values: np.ndarray, pad: float = 0.04) -> tuple[float, float]:
    """The finite range of ``values`` padded by ``pad`` of its span ((-1, 1) if none is finite)."""
    finite = np.asarray(values, float)
    finite = finite[np.isfinite(finite)]
    if not finite.size:
        return (-1.0, 1.0)
    lo, hi = float(finite.min()), float(finite.max())
    span = hi - lo if hi > lo else max(abs(lo), 1.0)
    return (lo - pad * span, hi + pad * span)


def log10_floor(values: np.ndarray) -> float:
    """log10 of the largest power of ten at or below the smallest positive value (0 if none)."""
    v = np.asarray(values, float)
    positive = v[np.isfinite(v) & (v > 0)]
    return float(np.floor(np.log10(positive.min()))) if positive.size else 0.0


def log_range(values, lows=(), highs=()) -> tuple[float, float]:
    """A log10 axis in whole decades over positive ``values`` and their band (``lows`` reach at most a
    decade below the values; a band that reaches 0 runs off the bottom)."""
    values, lows, highs = (np.asarray(a, float).ravel() for a in (values, lows, highs))
    bottom = max(log10_floor(np.concatenate([values, lows])), log10_floor(values) - 1)
    every = np.concatenate([values, highs])
    finite = every[np.isfinite(every) & (every > 0)]
    top = float(np.ceil(np.log10(finite.max()))) if finite.size else bottom + 1
    return (bottom, max(top, bottom + 1))


def axis_ticks(axes: Axes2D) -> tuple[list[tuple[float, str]], list[tuple[float, str]]]:
    """(data value, label) of the x and the y ticks: round values (decades on a log axis), as many as
    have room for their labels; or the explicit x ticks (categories)."""
    layout = axes.layout
    frame_w, frame_h = axes.width * layout.px, layout.px
    x_ticks = axes.x_ticks
    if x_ticks is None:
        (x0, x1) = axes.x_range

        def x_fits(ticks) -> bool:
            widest = max(text_size(tick_text(t))[0] for t in ticks)
            return (ticks[1] - ticks[0]) / ((x1 - x0) or 1.0) * frame_w >= widest + GAP

        most = int(np.clip(frame_w // 60, 2, 10))
        x_ticks = tuple((float(t), tick_text(t)) for t in nice_ticks(x0, x1, most, x_fits, axes.x_integer))
    (y0, y1) = axes.y_range

    def y_fits(ticks) -> bool:
        return len(ticks) < 2 or (ticks[1] - ticks[0]) / ((y1 - y0) or 1.0) * frame_h >= LABEL_HEIGHT + 2

    if axes.log_y:
        decades = np.arange(np.ceil(y0), np.floor(y1) + 1)
        y_values = next((decades[::k] for k in (1, 2, 3, 4, 5) if y_fits(decades[::k])), decades[::10])
    else:
        y_values = nice_ticks(y0, y1, _TICKS + 1, y_fits)
    return list(x_ticks), [(float(t), tick_text(t, axes.log_y)) for t in y_values]


def log_text(rec: rr.RecordingStream, path: str, points, labels: Sequence[str], colours) -> None:
    """Labels hanging from points (a label's box top-centred on its point; the points not drawn)."""
    positions = np.asarray(points, np.float32).reshape(-1, 2)
    text = rr.Points2D(positions, labels=list(labels), colors=colours, radii=0.0, show_labels=True)
    rec.log(path, text, static=True)


def log_axes(rec: rr.RecordingStream, path: str, axes: Axes2D) -> None:
    """The frame's axes under ``path/axes``: the two axis lines with tick marks (``lines``), the tick
    labels (``x_ticks``, ``y_ticks``) and the axis names (``names``: x under the x tick labels, y over
    the frame from the view's left edge)."""
    layout, u, w = axes.layout, axes.layout.units, axes.width
    x_ticks, y_ticks = axis_ticks(axes)
    xs = axes.to_view(np.array([p for p, _ in x_ticks]), np.full(len(x_ticks), axes.y_range[0]))[:, 0]
    ys = axes.to_view(np.full(len(y_ticks), axes.x_range[0]), np.array([p for p, _ in y_ticks]))[:, 1]
    strips = [np.array([[0, -1], [0, 0], [w, 0]], np.float32)]
    strips += [np.array([[x, 0], [x, u(_TICK)]], np.float32) for x in xs]
    strips += [np.array([[-u(_TICK), y], [0, y]], np.float32) for y in ys]
    thin = rr.components.Radius.ui_points(0.5)
    rec.log(f"{path}/axes/lines", rr.LineStrips2D(strips, colors=[AXIS_GREY], radii=thin), static=True)
    drops = axes.x_tick_drops or (0.0,) * len(x_ticks)
    x_at = [[x, u(_X_TICKS_AT + drop)] for x, drop in zip(xs, drops)]
    log_text(rec, f"{path}/axes/x_ticks", x_at, [t for _, t in x_ticks], [TEXT_GREY])
    y_at = [[-u(_TICK + 3 + text_size(t)[0] / 2), y - u(LABEL_HEIGHT / 2)] for (_, t), y in zip(y_ticks, ys)]
    log_text(rec, f"{path}/axes/y_ticks", y_at, [t for _, t in y_ticks], [TEXT_GREY])
    names = []
    if axes.x_name:
        names.append((axes.x_name, [w / 2, u(_X_TICKS_AT + layout.x_ticks_height + ROW_GAP)]))
    if axes.y_name:
        names.append((axes.y_name, [u(text_size(axes.y_name)[0] / 2 + 2 - LEFT), -1 - u(TOP - 2)]))
    log_text(rec, f"{path}/axes/names", [at for _, at in names], [n for n, _ in names], [TEXT_GREY])


def log_legend(
    rec: rr.RecordingStream, path: str, axes: Axes2D, entries: Sequence[tuple[str, Sequence[int]]]
) -> None:
    """``entries`` (name, colour) as coloured text at ``path/axes/legend``, where the layout put them
    (:func:`legend_plan`): right-aligned beside the y axis name, or in rows under the x axis name."""
    if not entries:
        return
    layout, u = axes.layout, axes.layout.units
    widths = [u(text_size(name)[0]) for name, _ in entries]
    at: list[list[float]] = [[0.0, 0.0]] * len(entries)
    if layout.legend_on_top:
        right = axes.width + u(RIGHT - 2)
        for i in reversed(range(len(entries))):
            at[i] = [right - widths[i] / 2, -1 - u(TOP - 2)]
            right -= widths[i] + u(GAP)
    else:
        for r, row in enumerate(layout.legend_rows):
            left, y = -u(LEFT - 2), u(layout.legend_at + r * (LABEL_HEIGHT + ROW_GAP))
            for i in row:
                at[i] = [left + widths[i] / 2, y]
                left += widths[i] + u(GAP)
    log_text(rec, f"{path}/axes/legend", at, [n for n, _ in entries], [c for _, c in entries])


# --- lines and bands ---------------------------------------------------------------------------------

#: Opacity of a band (blended in the viewer's sRGB: it looks about twice as strong as it reads).
BAND_ALPHA = 45


def plot_strips(axes: Axes2D, x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """A data line as view polylines, broken where a value is not finite (or not positive on a log
    axis, where it is drawn at the bottom edge)."""
    y = np.asarray(y, float)
    if axes.log_y:
        y = np.log10(np.where(y > 0, y, 10.0 ** axes.y_range[0]))
    ok = np.isfinite(y) & np.isfinite(np.asarray(x, float))
    points = axes.to_view(x, y)
    runs = np.split(np.arange(len(y)), np.flatnonzero(np.diff(ok.astype(int))) + 1)
    return [points[r] for r in runs if len(r) and ok[r[0]]]


def log_image_over(
    rec: rr.RecordingStream,
    path: str,
    pixels: np.ndarray,
    left: float,
    top: float,
    width: float,
    height: float,
) -> None:
    """An image stretched over a rectangle of view units (top-left corner, size; y points down). An
    RGBA image is blended (the viewer draws an image of opacity 1 opaque, black where transparent)."""
    rows, cols = pixels.shape[:2]
    rec.log(
        path,
        rr.Transform3D(translation=[left, top, 0.0], scale=[width / cols, height / rows, 1.0]),
        static=True,
    )
    rgba = pixels.shape[2] == 4
    image = rr.Image(pixels.copy(), color_model="RGBA" if rgba else "RGB", opacity=0.999 if rgba else None)
    rec.log(path, image, static=True)


def log_bar(rec: rr.RecordingStream, path: str, left: float, top: float, width: float, height: float, colour):
    """A filled rectangle (a bar) of view units: a one-colour 2x2 image stretched over it (crisp
    edges, where 2-D boxes are outlines and thick lines have round caps)."""
    pixels = np.empty((2, 2, 3), np.uint8)
    pixels[:] = colour[:3]
    log_image_over(rec, path, pixels, left, top, width, height)


@dataclass(frozen=True, eq=False)
class Line:
    """A line of a :class:`LinePlot`: its values over x, and a band (``low`` to ``high``) behind it."""

    name: str
    colour: Sequence[int]
    x: np.ndarray
    values: np.ndarray
    low: np.ndarray | None = None
    high: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class LinePlot:
    """A plot of lines at entity ``path`` (its view titled ``title``), y on a log10 axis unless not
    ``log_y``, a legend of (name, colour) entries."""

    path: str
    title: str
    y_name: str
    lines: Sequence[Line]
    legend: Sequence[tuple[str, Sequence[int]]] = ()
    x_name: str = "episode"
    log_y: bool = True
    x_integer: bool = True

    def layout(self, box: Box) -> Layout:
        return plot_layout(box, self.y_name, [n for n, _ in self.legend], bool(self.x_name))


def band_image(axes: Axes2D, lines: Sequence[Line]) -> np.ndarray:
    """An RGBA raster of the frame (a pixel per screen pixel in the default window), each line's band
    filled in its colour at :data:`BAND_ALPHA` (composited in order), transparent elsewhere; row 0 is
    the frame's top. Between two points a band's edges are straight in the view, as the lines are."""
    w = int(np.clip(round(axes.width * axes.layout.px), 16, 2400))
    h = int(np.clip(round(axes.layout.px), 16, 1200))
    (x0, x1) = axes.x_range
    x = x0 + (np.arange(w) + 0.5) / w * (x1 - x0)  # the data x of each pixel column
    height = (h - np.arange(h) - 0.5) / h  # each pixel row's height in the frame, 0 (bottom) to 1
    rgb, alpha = np.zeros((h, w, 3)), np.zeros((h, w, 1))
    for line in lines:
        xs = np.asarray(line.x, float)
        lo, hi = -axes.y_view(line.low), -axes.y_view(line.high)  # heights in the frame
        lo = np.where(np.isnan(lo) & np.isfinite(hi), -1.0, lo)  # a band to 0 on a log axis: off the bottom
        inside = (x >= xs[0]) & (x <= xs[-1])
        lo, hi = np.interp(x, xs, lo), np.interp(x, xs, hi)
        mask = inside & (height[:, None] >= lo) & (height[:, None] <= hi)
        a = BAND_ALPHA / 255 * mask[..., None]
        rgb = np.asarray(line.colour[:3], float) * a + rgb * (1 - a)
        alpha = a + alpha * (1 - a)
    straight = np.where(alpha > 0, rgb / np.maximum(alpha, 1e-12), 0)
    return np.concatenate([straight, alpha * 255], axis=2).round().astype(np.uint8)


def line_axes(plot: LinePlot, layout: Layout) -> Axes2D:
    """The axes of a line plot: x over every line, y over every value and band."""
    lines = plot.lines
    values = np.concatenate([np.asarray(line.values, float) for line in lines]) if lines else np.zeros(0)
    lows = [np.asarray(line.low, float) for line in lines if line.low is not None]
    highs = [np.asarray(line.high, float) for line in lines if line.high is not None]
    x = np.concatenate([np.asarray(line.x, float) for line in lines]) if lines else np.zeros(1)
    if plot.log_y:
        y_range = log_range(
            values, np.concatenate([np.zeros(0), *lows]), np.concatenate([np.zeros(0), *highs])
        )
    else:
        y_range = data_range(np.concatenate([values, *lows, *highs]))
    return Axes2D(
        data_range(x), y_range, plot.x_name, plot.y_name, layout, plot.log_y, x_integer=plot.x_integer
    )


def log_line_plot(rec: rr.RecordingStream, plot: LinePlot, layout: Layout) -> Axes2D:
    """A :class:`LinePlot`: the lines at ``path``, their bands behind them (``path/bands``), the axes and
    the legend (``path/axes``); returns its axes (to draw more on it)."""
    axes = line_axes(plot, layout)
    banded = [line for line in plot.lines if line.low is not None and line.high is not None]
    if banded:
        log_image_over(rec, f"{plot.path}/bands", band_image(axes, banded), 0.0, -1.0, axes.width, 1.0)
    strips, colours = [], []
    for line in plot.lines:
        pieces = plot_strips(axes, line.x, line.values)
        strips += pieces
        colours += [line.colour] * len(pieces)
    if strips:
        width = rr.components.Radius.ui_points(1.5)
        rec.log(plot.path, rr.LineStrips2D(strips, colors=colours, radii=width), static=True)
    log_axes(rec, plot.path, axes)
    log_legend(rec, plot.path, axes, plot.legend)
    return axes


# --- bars --------------------------------------------------------------------------------------------

#: Colour of the dots on the bars (e.g. seeds) and of the whiskers (intervals); half a whisker's cap
#: as a share of the bar's width; a bar's share of its slot and its widest (pixels).
DOT = [235, 235, 235]
WHISKER = [250, 250, 250]
_CAP_SHARE, _BAR_SHARE, _BAR_PX = 0.25, 0.6, 60.0


@dataclass(frozen=True, eq=False)
class BarPlot:
    """One bar per category at entity ``path`` (its view titled ``title``): the bar its ``means`` value
    (NaN: "n/a"), its interval (``lows`` to ``highs``) a whisker where it has width, its value over it
    (``fmt``; with ``(n=...)`` where its ``n`` values are fewer than ``of``), ``dots`` on it, its label
    under it, and a named y axis."""

    path: str
    title: str
    y_name: str
    labels: Sequence[str]
    colours: Sequence[Sequence[int]]
    means: Sequence[float]
    lows: Sequence[float] | None = None
    highs: Sequence[float] | None = None
    n: Sequence[int] | None = None
    of: Sequence[int] | None = None
    dots: Sequence[Sequence[float]] | None = None
    fmt: str = "{:.3g}"

    def value_texts(self, counts: bool = True) -> list[str]:
        """The value labels (with the counts where fewer, if ``counts``)."""
        texts = []
        for i, mean in enumerate(self.means):
            if not np.isfinite(mean):
                texts.append("n/a")
                continue
            fewer = counts and self.n is not None and self.of is not None and self.n[i] < self.of[i]
            texts.append(self.fmt.format(mean) + (f" (n={self.n[i]})" if fewer else ""))
        return texts


@dataclass(frozen=True)
class BarLayout:
    """How a bar plot's text fits its box: the labels as drawn under the bars (wrapped, and every other
    one dropped a row where they would touch; numbers where even that would not do, named in a ``key``
    of legend rows unless the key is elsewhere), the value labels as drawn (none where there is no
    room; ``staggered``: every other one lifted over its neighbours'), and the frame's :class:`Layout`."""

    layout: Layout
    labels: tuple[str, ...]
    drops: tuple[float, ...]
    values: tuple[str, ...]
    staggered: bool
    numbered: bool = False
    key: tuple[str, ...] = ()

    @property
    def value_room(self) -> float:
        """Pixels over the highest bar for its value label."""
        return (LABEL_HEIGHT + ROW_GAP) * (1 + self.staggered) if self.values else 0.0

    def view(self, plot: BarPlot) -> rrb.Spatial2DView:
        return plot_view(plot.path, plot.title, self.layout)


def _staggered(texts: Sequence[str], slot: float, most: float = np.inf):
    """``texts`` as labels of slots ``slot`` pixels wide, at most ``most`` pixels tall: wrapped to a
    slot each, else to two with every other one a row lower, breaking within words only if need be:
    (texts, drops), or None if none of these fit."""
    for within_words in (False, True):
        for slots in (1, 2):
            wrapped = [wrap(t, slots * slot - GAP, within_words) for t in texts]
            if None in wrapped:
                continue
            drop = max(text_size(t)[1] for t in wrapped[0::2]) + ROW_GAP if slots == 2 else 0.0
            drops = tuple(drop * (i % 2) for i in range(len(wrapped)))
            if max(d + text_size(t)[1] for t, d in zip(wrapped, drops)) <= most:
                return tuple(wrapped), drops
    return None


def bar_layout(plot: BarPlot, box: Box, key_elsewhere: bool = False) -> BarLayout:
    """Where a bar plot's text goes in ``box``: a slot of the frame's width per bar, the labels under
    the bars at most a third of the box's height (else numbers, and a key unless ``key_elsewhere``),
    each value over its bar (without its count, or not at all, where it would not fit)."""
    k = max(len(plot.labels), 1)
    slot = (box.width - LEFT - RIGHT) / k
    fitted = _staggered(plot.labels, slot, max(box.height / 3, 2 * LABEL_HEIGHT))
    numbered = fitted is None
    if numbered:
        fitted = tuple(str(i + 1) for i in range(k)), (0.0,) * k
    key = (
        tuple(f"{i + 1} {label}" for i, label in enumerate(plot.labels))
        if numbered and not key_elsewhere
        else ()
    )
    labels, drops = fitted
    tall = max((d + text_size(t)[1] for t, d in zip(labels, drops)), default=LABEL_HEIGHT)
    layout = plot_layout(box, plot.y_name, key, x_name=False, x_ticks_height=tall)
    values, staggered = (), False
    for texts in (plot.value_texts(), plot.value_texts(counts=False)):
        widest = max((text_size(t)[0] for t in texts), default=0.0)
        if widest <= 2 * slot - GAP:
            values = tuple(texts)
            staggered = widest > slot - GAP
            break
    return BarLayout(layout, labels, drops, values, staggered, numbered, key)


def log_bar_plot(rec: rr.RecordingStream, plot: BarPlot, box: Box, key_elsewhere: bool = False) -> Axes2D:
    """A :class:`BarPlot` in ``box``: bars (``path/bars/<i>``), whiskers (``intervals``), dots (``seeds``),
    value labels (``values``), the axes and labels (``axes``; a key at ``axes/legend``), and the numbers
    as data (``data``: label, mean, and where given ci_low, ci_high, n)."""
    fit = bar_layout(plot, box, key_elsewhere)
    layout, k = fit.layout, len(plot.labels)
    means = np.asarray(plot.means, float)
    lows = np.asarray(plot.lows if plot.lows is not None else means, float)
    highs = np.asarray(plot.highs if plot.highs is not None else means, float)
    dots = [np.asarray(d, float) for d in plot.dots] if plot.dots is not None else [np.zeros(0)] * k
    every = np.concatenate([[0.0], means, lows, highs, *dots])
    every = every[np.isfinite(every)]
    lo, hi = float(every.min()), float(every.max())
    span = hi - lo if hi > lo else 1.0
    room = min(fit.value_room / layout.px, 0.6)  # the frame's share over the highest value for its label
    y_range = (lo - 0.05 * span * (lo < 0), hi + span * room / (1 - room))
    ticks = tuple((i + 0.5, label) for i, label in enumerate(fit.labels))
    axes = Axes2D(
        (0.0, float(max(k, 1))), y_range, "", plot.y_name, layout, x_ticks=ticks, x_tick_drops=fit.drops
    )
    u, slot = layout.units, axes.width / max(k, 1)
    bar_width = min(_BAR_SHARE * slot, u(_BAR_PX))
    (zero,) = axes.y_view(np.zeros(1))
    whiskers, text_at, dot_at = [], [], []
    for i in range(k):
        x = (i + 0.5) * slot
        tip, low, high = axes.y_view(np.array([means[i], lows[i], highs[i]]))
        seeds = [y for y in axes.y_view(dots[i]) if np.isfinite(y)]
        dot_at += [[x, y] for y in seeds]
        if np.isfinite(tip) and tip != zero:
            top, bottom = min(tip, zero), max(tip, zero)
            log_bar(
                rec, f"{plot.path}/bars/{i}", x - bar_width / 2, top, bar_width, bottom - top, plot.colours[i]
            )
        if np.isfinite(low) and np.isfinite(high) and high < low:  # view y points down: an interval
            cap = _CAP_SHARE * bar_width
            whiskers += [
                np.array([[x, low], [x, high]], np.float32),
                np.array([[x - cap, low], [x + cap, low]], np.float32),
                np.array([[x - cap, high], [x + cap, high]], np.float32),
            ]
        if fit.values:
            highest = min(v for v in (tip, high, zero, *seeds) if np.isfinite(v))
            text_at.append([x, highest - u(LABEL_HEIGHT + ROW_GAP)])
    if whiskers:
        radius = rr.components.Radius.ui_points(1.0)
        rec.log(
            f"{plot.path}/intervals", rr.LineStrips2D(whiskers, colors=[WHISKER], radii=radius), static=True
        )
    if dot_at:
        radius = rr.components.Radius.ui_points(2.5)
        rec.log(
            f"{plot.path}/seeds",
            rr.Points2D(np.array(dot_at, np.float32), colors=[DOT], radii=radius),
            static=True,
        )
    if fit.values:
        if fit.staggered:  # every other label over its neighbours' (each only meets its neighbours)
            lift = u(LABEL_HEIGHT + ROW_GAP)
            for i in range(1, k, 2):
                neighbours = [text_at[j][1] - lift for j in (i - 1, i + 1) if j < k]
                text_at[i][1] = min(text_at[i][1], *neighbours)
        log_text(rec, f"{plot.path}/values", text_at, fit.values, [TEXT_GREY])
    log_axes(rec, plot.path, axes)
    log_legend(rec, plot.path, axes, list(zip(fit.key, plot.colours)))
    data = {"label": list(plot.labels), "mean": means.copy()}
    if plot.lows is not None and plot.highs is not None:
        data |= {"ci_low": lows.copy(), "ci_high": highs.copy()}
    if plot.n is not None:
        data["n"] = np.asarray(plot.n, np.int64)
    rec.log(f"{plot.path}/data", rr.AnyValues(**data), static=True)
    return axes


# --- a comparison tab --------------------------------------------------------------------------------

#: A comparison tab's rows: the TD plot's share of the height, each row of bars' share; bar plots in
#: a row at most; the shares of the TD plot and the notes beside it.
TD_SHARE, BAR_ROW_SHARE, BARS_PER_ROW = 3, 2, 3
NOTES_SHARES = (5, 2)
#: The y axis name of a comparison's mean |TD| by episode.
TD_Y_NAME = "mean |TD| (log scale)"


@dataclass(frozen=True, eq=False)
class Comparison:
    """A tab comparing variants, configurations or seeds: a line plot over the whole width (with a
    text view, ``notes`` as (origin, title), beside it), rows of bar plots under it. Bars whose names
    do not fit under them are numbered, the numbers keyed in the line plot's legend where it names
    the same things, else in the bar plot."""

    name: str
    td: LinePlot
    bar_rows: Sequence[Sequence[BarPlot]]
    notes: tuple[str, str] | None = None

    def boxes(self) -> tuple[Box, list[list[Box]]]:
        """The boxes of the line plot and of each bar plot in the default window."""
        rows = tab_boxes(
            [TD_SHARE] + [BAR_ROW_SHARE] * len(self.bar_rows),
            [NOTES_SHARES if self.notes else (1,)] + [[1] * len(row) for row in self.bar_rows],
        )
        return rows[0][0], rows[1:]

    def _keyed_here(self, plot: BarPlot) -> bool:
        return list(plot.labels) == [name for name, _ in self.td.legend]

    def plots(self) -> tuple[tuple[LinePlot, Layout], list[tuple[BarPlot, Box, bool]]]:
        """The line plot (its legend numbered where it keys bars) and its layout; each bar plot, its
        box and whether its key is the line plot's legend."""
        td_box, bar_boxes = self.boxes()
        bars = [
            (plot, box, self._keyed_here(plot))
            for row, boxes in zip(self.bar_rows, bar_boxes)
            for plot, box in zip(row, boxes)
        ]
        td = self.td
        if any(here and bar_layout(plot, box, here).numbered for plot, box, here in bars):
            legend = [(f"{i + 1} {name}", colour) for i, (name, colour) in enumerate(td.legend)]
            td = dataclasses.replace(td, legend=legend)
        return (td, td.layout(td_box)), bars


def log_comparison(rec: rr.RecordingStream, comparison: Comparison) -> None:
    """Every plot of a :class:`Comparison` (what :func:`comparison_view` shows)."""
    (td, layout), bars = comparison.plots()
    log_line_plot(rec, td, layout)
    for plot, box, key_elsewhere in bars:
        log_bar_plot(rec, plot, box, key_elsewhere)


def comparison_view(comparison: Comparison) -> rrb.Vertical:
    """The tab of a :class:`Comparison`."""
    (td, layout), bars = comparison.plots()
    top: rrb.Container | rrb.View = plot_view(td.path, td.title, layout)
    if comparison.notes:
        origin, title = comparison.notes
        top = rrb.Horizontal(
            top, rrb.TextDocumentView(origin=origin, name=title), column_shares=list(NOTES_SHARES)
        )
    views = iter(bar_layout(plot, box, here).view(plot) for plot, box, here in bars)
    rows = [rrb.Horizontal(*(next(views) for _ in row)) for row in comparison.bar_rows]
    return rrb.Vertical(top, *rows, row_shares=[TD_SHARE] + [BAR_ROW_SHARE] * len(rows), name=comparison.name)
