"""Figures of the comparison report. Every plot function takes an ``Axes`` first.

Figures are built with :class:`matplotlib.figure.Figure` (no pyplot state, the
Agg canvas), so they work headless and in worker threads; :func:`save_figure`
writes PNG and SVG.

Conventions
-----------
* Every default axis label carries its unit: positions and errors in metres
  (``m``), headings in radians (``rad``), times in microseconds (``us``),
  memory in megabytes (``MB``). Labels that only the caller can phrase are
  parameters; :func:`with_unit` appends a unit to such a label.
* Each method gets a colour, a marker and a line style, fixed by its position
  in the method order (:func:`method_styles`), so lines that coincide stay
  visible; a series equal (``numpy.allclose``) to one drawn earlier on the same
  axes is labelled ``"<name> (identical to <earlier>)"`` and drawn with hollow,
  larger markers around the earlier one's.
* Titles never overflow: :func:`save_figure` wraps every axes title to its
  axes' width and the figure title to the figure's width (:func:`fit_titles`);
  figures use the constrained layout engine so wrapped titles get room.
* Map axes are limited to the plotted landmarks and trajectories (with a
  margin), never to the hybrid's grid; the grid is drawn only when given.
* On data without ground truth nothing is called "truth": map functions take a
  ``reference_label`` (``"truth"`` or ``"reference"``).
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure, SubFigure  # noqa: E402
from matplotlib.text import Text  # noqa: E402
from numpy.typing import ArrayLike, NDArray  # noqa: E402

from compare.core.metrics import fit_loglog  # noqa: E402
from compare.data.io import atomic_write_bytes  # noqa: E402
from hybrid.data import Grid  # noqa: E402

__all__ = ["new_figure", "save_figure", "covariance_ellipses", "plot_map",
           "plot_cell_distribution", "plot_series", "plot_convergence", "plot_step_times",
           "plot_scaling", "plot_accuracy_vs_cost", "plot_anchor_sweep", "plot_band",
           "method_colours", "method_styles", "with_unit", "wrap_title", "set_title",
           "fit_titles"]

#: Marker cycle of :func:`method_styles` (10 entries).
MARKERS: tuple[str, ...] = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "*")
#: Line-style cycle of :func:`method_styles` (4 entries: with the 10 markers, the
#: first 20 methods get distinct (marker, line style) pairs).
LINESTYLES: tuple[Any, ...] = ("-", "--", "-.", ":")

Style = dict[str, Any]


# --------------------------------------------------------------------------- styles

def method_colours(names: Sequence[str]) -> dict[str, tuple]:
    """A stable colour per method name (tab10 order of first appearance).

    Parameters
    ----------
    names : sequence of str
        Method names; repeats are ignored after the first appearance.

    Returns
    -------
    dict of str to RGBA tuple
    """
    cmap = matplotlib.colormaps["tab10"]
    return {n: cmap(i % 10) for i, n in enumerate(dict.fromkeys(names))}


def method_styles(names: Sequence[str]) -> dict[str, Style]:
    """Colour, marker and line style per method, deterministic by method order.

    Method ``i`` (order of first appearance) gets colour ``tab10[i % 10]``,
    marker ``MARKERS[i % 10]`` and line style ``LINESTYLES[i % 4]``, so two
    methods whose curves coincide are still told apart by marker and dash.

    Parameters
    ----------
    names : sequence of str

    Returns
    -------
    dict of str to dict
        ``{"color": ..., "marker": ..., "linestyle": ...}`` per name, ready to be
        passed as keyword arguments to ``Axes.plot``.
    """
    colours = method_colours(names)
    return {n: {"color": colours[n], "marker": MARKERS[i % len(MARKERS)],
                "linestyle": LINESTYLES[i % len(LINESTYLES)]}
            for i, n in enumerate(colours)}


def _styles_for(names: Sequence[str], colours: Mapping[str, Any] | None,
                styles: Mapping[str, Style] | None) -> dict[str, Style]:
    """The style of each of ``names``: ``styles[name]`` when given, else the cycle by
    position in ``names``; ``colours[name]`` overrides the colour."""
    out = method_styles(names)
    for n in out:
        if styles is not None and n in styles:
            out[n] = {**out[n], **styles[n]}
        if colours is not None and n in colours:
            out[n]["color"] = colours[n]
    return out


def _markevery(n: int, i: int, n_marks: int = 12) -> Any:
    """About ``n_marks`` markers along a line of ``n`` points, shifted by the method
    index ``i`` so that markers of coinciding lines do not sit on each other."""
    if n <= 2 * n_marks:
        return None
    every = max(1, n // n_marks)
    return ((i * max(1, every // 3)) % every, every)


def _same(a: tuple[NDArray, ...], b: tuple[NDArray, ...]) -> bool:
    return all(x.shape == y.shape and np.allclose(x, y, equal_nan=True)
               for x, y in zip(a, b, strict=True))


def _identical_to(name: str, arrays: tuple[NDArray, ...],
                  drawn: list[tuple[str, tuple[NDArray, ...]]]) -> str | None:
    """The earlier series in ``drawn`` whose arrays equal ``arrays`` (``numpy.allclose``,
    NaN equal to NaN), or None; records ``(name, arrays)`` in ``drawn``."""
    arrays = tuple(np.asarray(a, dtype=float) for a in arrays)
    match = next((other for other, prev in drawn if _same(arrays, prev)), None)
    drawn.append((name, arrays))
    return match


def _label_and_overlay(name: str, arrays: tuple[NDArray, ...],
                       drawn: list[tuple[str, tuple[NDArray, ...]]], note: bool,
                       markersize: float) -> tuple[str, dict[str, Any]]:
    """Legend label and extra line properties of a series.

    A series identical to an earlier one is labelled ``"<name> (identical to X)"``
    (when ``note``) and drawn with hollow, larger markers, so the earlier series'
    markers stay visible inside them.
    """
    other = _identical_to(name, arrays, drawn)
    if other is None:
        return name, {}
    label = f"{name} (identical to {other})" if note else name
    return label, {"markerfacecolor": "none", "markersize": 1.8 * markersize,
                   "markeredgewidth": 1.3}


# --------------------------------------------------------------------------- labels, titles

def with_unit(label: str, unit: str | None) -> str:
    """``"label (unit)"``, or ``label`` unchanged when ``unit`` is empty or the label
    already ends with ``"(unit)"``.

    Examples
    --------
    >>> with_unit("position error", "m")
    'position error (m)'
    """
    if not unit or label.rstrip().endswith(f"({unit})"):
        return label
    return f"{label} ({unit})" if label else f"({unit})"


def wrap_title(text: str, width: int = 60) -> str:
    """``text`` wrapped to lines of at most ``width`` characters (existing line breaks
    are kept; words are not split)."""
    return "\n".join(textwrap.fill(line, width=max(8, int(width)), break_long_words=False)
                     or line for line in text.split("\n"))


def _renderer(fig: Figure | SubFigure):
    canvas = fig.canvas
    if hasattr(canvas, "get_renderer"):
        return canvas.get_renderer()
    return FigureCanvasAgg(fig.figure).get_renderer()  # attaches itself to the figure


def _fit_text(t: Text, max_width_px: float, renderer) -> bool:
    """Re-wrap ``t`` until its rendered width is at most ``max_width_px``; whether it
    changed."""
    text = t.get_text()
    if not text or max_width_px <= 0:
        return False
    w = t.get_window_extent(renderer).width
    if w <= max_width_px:
        return False
    flat = " ".join(text.split())
    n = max(8, int(len(flat) * max_width_px / w))
    for _ in range(200):
        t.set_text(wrap_title(flat, n))
        if t.get_window_extent(renderer).width <= max_width_px or n <= 8:
            break
        n -= max(1, n // 20)
    return t.get_text() != text


def set_title(ax: Axes, text: str, **kw) -> Text:
    """``ax.set_title(text)`` wrapped to the width of ``ax`` (measured with the Agg
    renderer); keyword arguments go to :meth:`Axes.set_title`."""
    t = ax.set_title(text, **kw)
    _fit_text(t, ax.get_window_extent(_renderer(ax.figure)).width, _renderer(ax.figure))
    return t


def fit_titles(fig: Figure) -> bool:
    """Wrap every visible axes title to its axes' width and the figure title
    (``suptitle``) to the figure width, after a layout pass, so that no title is
    clipped or runs into a neighbouring panel; whether any title changed. Called by
    :func:`save_figure`."""
    renderer = _renderer(fig)
    fig.draw_without_rendering()       # run the layout engine: final axes sizes
    changed = False
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        width = ax.get_window_extent(renderer).width
        for t in (ax.title, getattr(ax, "_left_title", None), getattr(ax, "_right_title", None)):
            if t is not None:
                changed |= _fit_text(t, width, renderer)
    sup = getattr(fig, "_suptitle", None)
    if sup is not None:
        changed |= _fit_text(sup, 0.98 * fig.bbox.width, renderer)
    return changed


# --------------------------------------------------------------------------- figures

def new_figure(nrows: int = 1, ncols: int = 1, *, width: float = 6.0,
               height: float = 4.5, **kw) -> tuple[Figure, NDArray]:
    """A Figure with an ``(nrows, ncols)`` array of Axes (always 2-D).

    Parameters
    ----------
    nrows, ncols : int
    width, height : float
        Size of one panel, inches.
    **kw
        Passed to :meth:`Figure.subplots` (e.g. ``sharex``).

    Returns
    -------
    fig : Figure
        Agg canvas, constrained layout engine (titles and labels get room).
    axes : ndarray of Axes, shape (nrows, ncols)
    """
    fig = Figure(figsize=(width * ncols, height * nrows))
    FigureCanvasAgg(fig)
    fig.set_layout_engine("constrained")
    axes = np.atleast_2d(fig.subplots(nrows, ncols, squeeze=False, **kw))
    return fig, axes


def save_figure(fig: Figure, stem: str | Path) -> list[Path]:
    """Write ``<stem>.png`` (120 dpi) and ``<stem>.svg`` after wrapping the titles
    (:func:`fit_titles`).

    Each file is drawn in memory and written atomically
    (:func:`compare.data.io.atomic_write_bytes`): a full disk or an interrupt leaves the
    earlier file or none, never a truncated one.

    Returns
    -------
    list of Path
        The PNG and the SVG path.

    Raises
    ------
    OSError
        Naming the file that could not be written.
    """
    stem = Path(stem)
    changed = fit_titles(fig)
    if fig.get_layout_engine() is not None:
        # the layout of fit_titles' pass (one more if a title was re-wrapped), then keep it:
        # each savefig would otherwise run the (constrained) layout again, most of a
        # figure's drawing time
        if changed:
            fig.draw_without_rendering()
        fig.set_layout_engine("none")
    out = []
    formats: tuple[tuple[str, dict[str, Any]], ...] = (("png", {"dpi": 120}), ("svg", {}))
    for ext, kw in formats:
        p = stem.parent / f"{stem.name}.{ext}"  # not with_suffix: stems may contain dots
        buf = io.BytesIO()
        fig.savefig(buf, format=ext, **kw)
        atomic_write_bytes(p, buf.getvalue())
        out.append(p)
    return out


def _limit_log_axis(ax: Axes, values: Sequence[NDArray], decades: float = 6.0) -> None:
    """Log y axis spanning at most ``decades`` below the largest positive value (an error
    of exactly 0, e.g. at the known initial pose, would otherwise stretch it over 300
    decades and make tick layout very slow)."""
    pos = np.concatenate([np.asarray(v, dtype=float).ravel() for v in values] or [np.zeros(0)])
    pos = pos[np.isfinite(pos) & (pos > 0)]
    ax.set_yscale("log")
    if pos.size:
        hi = pos.max()
        ax.set_ylim(max(pos.min(), hi * 10.0 ** -decades) / 1.5, hi * 1.5)


def _positive(y: NDArray) -> NDArray:
    return np.where(y > 0, y, np.nan)


def _legend(ax: Axes, **kw) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**{"fontsize": "small", **kw})


# --------------------------------------------------------------------------- maps

def covariance_ellipses(mean: ArrayLike, cov: ArrayLike, nsigma: float = 2.0,
                        n_points: int = 48) -> NDArray[np.float64]:
    """Outlines of ``nsigma`` covariance ellipses.

    Parameters
    ----------
    mean : array_like, shape (n, 2)
        Centres, m.
    cov : array_like, shape (n, 2, 2)
        Covariances, m^2. Symmetric PSD (negative eigenvalues are clipped to 0).
    nsigma : float
        Scale of the ellipse (Mahalanobis radius).
    n_points : int
        Vertices per outline.

    Returns
    -------
    ndarray, shape (n, n_points, 2)
        ``mean + nsigma * V sqrt(L) (cos t, sin t)``, m.
    """
    m = np.asarray(mean, dtype=float)
    c = np.asarray(cov, dtype=float)
    w, V = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    A = V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]            # (n, 2, 2)
    t = np.linspace(0.0, 2 * np.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)])                        # (2, p)
    return m[:, None, :] + nsigma * np.swapaxes(A @ circle, -1, -2)


def _xy_points(*arrays: ArrayLike | None) -> NDArray[np.float64]:
    """The finite (x, y) rows of every given array (first two columns), stacked."""
    pts = [np.asarray(a, dtype=float).reshape(-1, np.shape(a)[-1])[:, :2]
           for a in arrays if a is not None and np.size(a)]
    if not pts:
        return np.zeros((0, 2))
    p = np.concatenate(pts)
    return p[np.isfinite(p).all(1)]


def _map_axes(ax: Axes, grid: Grid | None = None, points: ArrayLike | None = None, *,
              margin: float = 0.05, unit: str = "m") -> Axes:
    """Equal-aspect x/y axes limited to the data.

    The limits are autoscaled to the data of the axes (``points`` are added to
    the data limits; the grid's lines and covariance ellipses are not part of
    them) with ``margin`` on every side; equal aspect widens the shorter side
    (``adjustable="datalim"``), so the limits always contain the data. The
    grid's rectangle is used only when nothing is plotted.

    Parameters
    ----------
    grid : Grid, optional
        Fallback extent when no point is given.
    points : array_like, shape (n, 2), optional
        Points the limits must contain, m. When given but empty, the grid's
        rectangle is used; when None, whatever the axes already hold.
    margin : float
        Fraction of the data range added on every side.
    unit : str
        Length unit of both axes.
    """
    p = _xy_points(points)
    if len(p):
        ax.update_datalim(p)
    if len(p) or (points is None and ax.has_data()):
        ax.margins(margin)
        ax.autoscale(True)
        ax.autoscale_view()
    elif grid is not None:
        ax.set_xlim(grid.x_min, grid.x_max)
        ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(with_unit("x", unit))
    ax.set_ylabel(with_unit("y", unit))
    return ax


def _draw_grid(ax: Axes, grid: Grid, max_cells: int = 2500) -> None:
    """Faint cell lines of ``grid`` (skipped above ``max_cells`` cells); they do not
    take part in the axis limits."""
    if grid.nx * grid.ny > max_cells:
        return
    segs = ([[(x, grid.y_min), (x, grid.y_max)] for x in grid.edges_x]
            + [[(grid.x_min, y), (grid.x_max, y)] for y in grid.edges_y])
    ax.add_collection(LineCollection(segs, colors="0.9", linewidths=0.5, zorder=0),
                      autolim=False)


def _reference_word(reference_label: str) -> str:
    """``"true"`` for ``"truth"``, else the label itself (``"reference"``)."""
    return "true" if reference_label == "truth" else reference_label


def plot_map(ax: Axes, *, truth: ArrayLike | None = None, true_path: ArrayLike | None = None,
             path: ArrayLike | None = None, estimate: ArrayLike | None = None,
             cov: ArrayLike | None = None, argmax: ArrayLike | None = None,
             anchors: ArrayLike | None = None, nsigma: float = 2.0, colour=None,
             grid: Grid | None = None, label: str | None = None,
             reference_label: str = "truth", linestyle: Any = "-",
             margin: float = 0.05) -> Axes:
    """Map: reference landmarks and path, estimated path, landmark estimates with ellipses.

    Parameters
    ----------
    truth : array_like, shape (L, 2), optional
        Reference landmark positions (black crosses), m: ground truth, or on data
        without it the reference solution.
    true_path, path : array_like, shape (T, 2+), optional
        Reference (grey) and estimated (coloured) trajectories, m (columns beyond
        the second, e.g. heading, are ignored).
    estimate : array_like, shape (n, 2), optional
        Landmark point estimates (dots), m.
    cov : array_like, shape (n, 2, 2), optional
        Their covariances, m^2: ``nsigma`` ellipses (not used for the limits).
    argmax : array_like, shape (n, 2), optional
        Discrete methods: the most probable cell centre (squares), m.
    anchors : array_like, shape (K, 2), optional
        Anchor positions (triangles), m.
    colour : colour, optional
        Of the estimated path and estimates.
    grid : Grid, optional
        Drawn as faint cell lines when given; it does not set the limits (the
        plotted points do; the grid's rectangle only when nothing is plotted).
    label : str, optional
        Method name for the legend entries.
    reference_label : {"truth", "reference"} or str
        What the reference is called: ``"truth"`` gives "true path" / "true
        landmarks", ``"reference"`` gives "reference path" / "reference landmarks".
    linestyle : line style
        Of the estimated path.
    margin : float
        Fraction of the data extent added around it.
    """
    ref = _reference_word(reference_label)
    if grid is not None:
        _draw_grid(ax, grid)
    if true_path is not None and np.size(true_path):
        tp = np.asarray(true_path)
        ax.plot(tp[:, 0], tp[:, 1], color="0.6", lw=1.0, label=f"{ref} path")
    if path is not None and np.size(path):
        p = np.asarray(path)
        ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.0, alpha=0.8, linestyle=linestyle,
                label=f"{label} path" if label else "estimated path")
    if truth is not None and np.size(truth):
        t = np.asarray(truth)
        ax.scatter(t[:, 0], t[:, 1], marker="x", color="k", s=40, label=f"{ref} landmarks",
                   zorder=4)
    if anchors is not None and np.size(anchors):
        a = np.asarray(anchors)
        ax.scatter(a[:, 0], a[:, 1], marker="^", color="k", s=60, label="anchors", zorder=4)
    if estimate is not None and np.size(estimate):
        e = np.asarray(estimate)
        ax.scatter(e[:, 0], e[:, 1], s=14, color=colour, zorder=5,
                   label=f"{label} estimate" if label else "estimate")
        if cov is not None:
            c = np.asarray(cov)
            ok = np.isfinite(c).all((1, 2)) & np.isfinite(e).all(1)
            if ok.any():
                # matplotlib stub: an (N, k, 2) array is a valid sequence of segments
                ax.add_collection(LineCollection(covariance_ellipses(e[ok], c[ok], nsigma),  # type: ignore[arg-type]
                                                 colors=[colour or "C0"], linewidths=0.8,
                                                 label=f"{nsigma:g}-sigma"), autolim=False)
    if argmax is not None and np.size(argmax):
        g = np.asarray(argmax)
        ax.scatter(g[:, 0], g[:, 1], s=30, marker="s", facecolors="none",
                   edgecolors=colour, zorder=5, label="argmax cell")
    pts = _xy_points(true_path, path, truth, anchors, estimate, argmax)
    return _map_axes(ax, grid, pts, margin=margin)


def plot_cell_distribution(ax: Axes, grid: Grid, offsets: ArrayLike, cells: ArrayLike,
                           probs: ArrayLike, *, truth: ArrayLike | None = None,
                           cmap: str = "viridis", reference_label: str = "truth",
                           margin: float = 0.05) -> Axes:
    """Every landmark's distribution over map cells, summed into one image.

    Parameters
    ----------
    grid : Grid
        The map grid of the distributions (cells in m).
    offsets, cells, probs : array_like
        CSR layout of :class:`hybrid.contract.CellDistribution`.
    truth : array_like, shape (n, 2), optional
        Reference positions (red crosses), m.
    reference_label : {"truth", "reference"} or str
        Legend name of ``truth``.
    margin : float
        The limits are the cells holding mass and the reference points, enlarged
        by this fraction.
    """
    c = np.asarray(cells, dtype=np.int64)
    w = np.asarray(probs, dtype=float)
    img = np.bincount(c, weights=w, minlength=grid.n_cells).reshape(grid.ny, grid.nx)
    # draw only the block of cells that holds mass or a reference point (the limits
    # follow the data, and a large map grid is not rasterised for nothing)
    iy, ix = np.nonzero(img > 0)
    if truth is not None and np.size(truth):
        t = np.asarray(truth, dtype=float)[:, :2]
        tin = t[np.isfinite(t).all(1) & grid.contains(t)]
        if len(tin):
            tx, ty = grid.cell_ij(tin)
            ix, iy = np.concatenate([ix, tx]), np.concatenate([iy, ty])
    if len(ix):
        x0, x1, y0, y1 = ix.min(), ix.max() + 1, iy.min(), iy.max() + 1
    else:
        x0, x1, y0, y1 = 0, grid.nx, 0, grid.ny
    mesh = ax.pcolormesh(grid.edges_x[x0:x1 + 1], grid.edges_y[y0:y1 + 1],
                         np.ma.masked_equal(img[y0:y1, x0:x1], 0.0), cmap=cmap,
                         vmin=0.0, vmax=1.0, shading="flat")
    ax.figure.colorbar(mesh, ax=ax, label="P(cell) (probability, summed over landmarks)")
    if truth is not None and np.size(truth):
        t = np.asarray(truth)
        ax.scatter(t[:, 0], t[:, 1], marker="x", color="r", s=30, label=reference_label)
    return _map_axes(ax, grid, margin=margin)


# --------------------------------------------------------------------------- lines

def plot_series(ax: Axes, series: Mapping[str, tuple[ArrayLike, ArrayLike]], *,
                xlabel: str = "step", ylabel: str = "", logy: bool = False,
                colours: Mapping[str, tuple] | None = None,
                band: Mapping[str, tuple[ArrayLike, ArrayLike]] | None = None,
                styles: Mapping[str, Style] | None = None, xunit: str | None = None,
                yunit: str | None = None, note_identical: bool = True) -> Axes:
    """One line per method (e.g. pose error against time), optional band.

    Parameters
    ----------
    series : mapping of name to (x, y)
        ``x, y : array_like, shape (T,)``. Drawn in mapping order; method ``i``
        gets marker and line style ``i`` of :func:`method_styles`.
    xlabel, ylabel : str
        Axis labels; :func:`with_unit` appends ``xunit`` / ``yunit`` when given.
    logy : bool
        Log y axis (non-positive values are not drawn).
    colours : mapping of name to colour, optional
        Overrides the colour of the style cycle (e.g. :func:`method_colours`
        over the whole report, so a method keeps its colour across figures).
    band : mapping of name to (lo, hi), optional
        Shaded band per method (e.g. min-max over seeds).
    styles : mapping of name to style dict, optional
        Full styles (:func:`method_styles` over the whole report).
    note_identical : bool
        Label a series equal to an earlier one ``"<name> (identical to <earlier>)"``.
    """
    st = _styles_for(list(series), colours, styles)
    ys = []
    drawn: list[tuple[str, tuple[NDArray, ...]]] = []
    for i, (name, (x, y)) in enumerate(series.items()):
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if logy:
            y = _positive(y)
        ys.append(y)
        lab, over = _label_and_overlay(name, (x, y), drawn, note_identical, 4.0)
        ax.plot(x, y, label=lab, lw=1.2, markevery=_markevery(len(x), i),
                **{"markersize": 4.0, **st[name], **over})
        if band is not None and name in band:
            lo, hi = (np.asarray(b, dtype=float) for b in band[name])
            if logy:
                lo = _positive(lo)
            ax.fill_between(x, lo, hi, color=st[name]["color"], alpha=0.2, lw=0)
    if logy:
        _limit_log_axis(ax, ys)
    ax.set_xlabel(with_unit(xlabel, xunit))
    ax.set_ylabel(with_unit(ylabel, yunit))
    ax.grid(True, alpha=0.3)
    _legend(ax)
    return ax


def plot_band(ax: Axes, x: ArrayLike, y_runs: ArrayLike, label: str, *,
              colour: Any = None, style: Style | None = None,
              quantiles: tuple[float, float] = (0.1, 0.9), xlabel: str = "step",
              ylabel: str = "landmark error (m)", logy: bool = False,
              alpha: float = 0.25) -> Axes:
    """Median over Monte Carlo runs with a quantile band (default 10-90 %).

    Call once per method on the same axes to compare convergence curves over
    seeds; pass ``style=method_styles(names)[name]`` to keep the method's look.

    Parameters
    ----------
    x : array_like, shape (T,)
        Common abscissa (e.g. checkpoint steps).
    y_runs : array_like, shape (n_runs, T)
        One row per run (seed); NaN entries are ignored per column.
    label : str
        Legend name of the median line; the band is labelled with the quantiles
        and the number of runs (no band from a single run).
    colour : colour, optional
        Overrides the style's colour.
    quantiles : (float, float)
        Lower and upper quantile of the band, in [0, 1].
    xlabel, ylabel : str
        Axis labels (give the unit).
    logy : bool
        Log y axis (non-positive values are not drawn).
    """
    xs = np.asarray(x, dtype=float)
    y = np.atleast_2d(np.asarray(y_runs, dtype=float))
    if y.shape[1] != xs.shape[0]:
        raise ValueError(f"y_runs must have shape (n_runs, {xs.shape[0]}), got {y.shape}")
    q0, q1 = quantiles
    if not 0.0 <= q0 <= q1 <= 1.0:
        raise ValueError(f"quantiles must satisfy 0 <= lo <= hi <= 1, got {quantiles}")
    if logy:
        y = _positive(y)
    have = np.isfinite(y).any(0)
    med = np.full(xs.shape, np.nan)
    lo, hi = med.copy(), med.copy()
    if have.any():
        med[have] = np.nanmedian(y[:, have], axis=0)
        lo[have], hi[have] = np.nanquantile(y[:, have], [q0, q1], axis=0)
    st = dict(style or {"color": colour, "linestyle": "-"})
    if colour is not None:
        st["color"] = colour
    (line,) = ax.plot(xs, med, label=f"{label} (median)", lw=1.3, markersize=4,
                      markevery=_markevery(len(xs), len(ax.get_lines())), **st)
    n_runs = int(np.isfinite(y).any(axis=1).sum())
    if n_runs > 1:  # one run has no spread: no band, and no legend entry for one
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=alpha, lw=0,
                        label=f"{label}: {100 * q0:g}-{100 * q1:g} % of {n_runs} runs")
    if logy:
        prev = [ln.get_ydata() for ln in ax.get_lines()]
        _limit_log_axis(ax, prev + [lo, hi])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    _legend(ax)
    return ax


def plot_convergence(ax: Axes, steps: ArrayLike, values: ArrayLike, *,
                     threshold: float | None = None, ids: ArrayLike | None = None,
                     ylabel: str = "landmark error (m)", logy: bool = False,
                     xlabel: str = "step") -> Axes:
    """Each landmark's error (or P(true cell)) at the checkpoints, one line per landmark.

    Parameters
    ----------
    steps : array_like, shape (S,)
    values : array_like, shape (S, n)
        Errors in m (default label), or probabilities (pass
        ``ylabel="P(true cell)"``).
    threshold : float, optional
        Drawn as a dashed black line.
    ids : array_like, shape (n,), optional
        Landmark ids for the legend (only when n <= 6).
    ylabel, xlabel : str
        Axis labels.
    logy : bool
        Log y axis (non-positive values are not drawn).

    Notes
    -----
    Landmark ``k`` gets colour ``tab20[k % 20]`` and line style ``k % 4`` of
    :data:`LINESTYLES`, so equal curves of two landmarks remain distinguishable.
    """
    v = np.asarray(values, dtype=float)
    if logy:
        v = _positive(v)
    s = np.asarray(steps)
    cmap = matplotlib.colormaps["tab20"]
    idv = None if ids is None else np.asarray(ids)
    for k in range(v.shape[1]):
        lab = f"lm {int(idv[k])}" if idv is not None and v.shape[1] <= 6 else None
        ax.plot(s, v[:, k], lw=0.9, color=cmap(k % 20), label=lab,
                linestyle=LINESTYLES[k % len(LINESTYLES)])
    if threshold is not None:
        ax.axhline(threshold, ls="--", color="k", lw=0.8, label="threshold")
    if logy:
        _limit_log_axis(ax, [v] + ([np.array([threshold])] if threshold else []))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize="x-small", ncol=2)
    return ax


def plot_step_times(ax: Axes, times_us: Mapping[str, ArrayLike], *,
                    colours: Mapping[str, tuple] | None = None,
                    ylabel: str = "time per step (us)") -> Axes:
    """Distribution of per-step wall times per method (box plots, log scale).

    Parameters
    ----------
    times_us : mapping of name to array_like, shape (T,)
        Per-step wall times, microseconds (values below 1e-3 us are clipped).
    colours : mapping of name to colour, optional
    ylabel : str
    """
    names = [n for n, t in times_us.items() if len(np.asarray(t))]
    data = [np.maximum(np.asarray(times_us[n], dtype=float), 1e-3) for n in names]
    if data:
        bp = ax.boxplot(data, tick_labels=names, showfliers=True, whis=(5, 95),
                        patch_artist=True, flierprops={"markersize": 2})
        for patch, n in zip(bp["boxes"], names, strict=True):
            if colours is not None and n in colours:
                patch.set_facecolor(colours[n])
                patch.set_alpha(0.5)
    ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.tick_params(axis="x", labelrotation=30)
    ax.grid(True, axis="y", alpha=0.3)
    return ax


def _per_size(x: ArrayLike, *ys: ArrayLike) -> tuple[NDArray, ...]:
    """Unique finite positive ``x`` and the median of each ``y`` over equal ``x``
    (entries with a non-finite or non-positive value are dropped first)."""
    x = np.asarray(x, dtype=float)
    yy = [np.asarray(y, dtype=float) for y in ys]
    ok = np.isfinite(x) & (x > 0)
    for y in yy:
        if y.shape != x.shape:
            raise ValueError(f"arrays must have the same shape as the sizes {x.shape}, "
                             f"got {y.shape}")
        ok &= np.isfinite(y) & (y > 0)
    x = x[ok]
    yy = [y[ok] for y in yy]
    us = np.unique(x)
    return (us, *[np.array([np.median(y[x == u]) for u in us]) for y in yy])


def plot_scaling(ax: Axes, data: Mapping[str, tuple[ArrayLike, ArrayLike]], *,
                 ylabel: str = "median time per step (us)",
                 xlabel: str = "map size M (landmarks)",
                 colours: Mapping[str, tuple] | None = None,
                 fit: bool = True, styles: Mapping[str, Style] | None = None,
                 note_identical: bool = True,
                 stopped: Mapping[str, float] | None = None) -> dict[str, float]:
    """Log-log scaling plot: per-seed points, the median per size with the min-max
    spread over seeds, and the least-squares line through all points in log-log.

    Parameters
    ----------
    data : mapping of name to (sizes, values)
        One entry per method; several values per size are Monte Carlo seeds.
    ylabel, xlabel : str
        Axis labels (give the unit: us, m, MB).
    colours, styles : mapping, optional
        As in :func:`plot_series`.
    fit : bool
        Draw the fitted power law (dotted).
    note_identical : bool
        Label a method whose medians equal an earlier one's "(identical to X)".
    stopped : mapping of name to float, optional
        The smallest size at which a method was stopped by the sweep's time budget
        (timed out there, larger sizes skipped): a dashed vertical line in the method's
        colour, named in its legend entry. A name may be absent from ``data``.

    Returns
    -------
    dict of str to float
        Fitted slope per method (NaN when fewer than two sizes).
    """
    stopped = dict(stopped or {})
    data = {**data, **{n: ([], []) for n in stopped if n not in data}}
    st = _styles_for(list(data), colours, styles)
    slopes = {}
    drawn: list[tuple[str, tuple[NDArray, ...]]] = []
    for name, (x, y) in data.items():
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
        x, y = x[ok], y[ok]
        c = st[name]["color"]
        slope, b, _ = fit_loglog(x, y)
        slopes[name] = slope
        where = stopped.get(name)
        if where is not None and np.isfinite(where) and where > 0:
            ax.axvline(where, color=c, ls="--", lw=0.9, alpha=0.8,
                       label=f"{name}: stopped by the budget at M={_compact(where)}")
        if not len(x):
            continue
        us = np.unique(x)
        med = np.array([np.median(y[x == u]) for u in us])
        lo = np.array([y[x == u].min() for u in us])
        hi = np.array([y[x == u].max() for u in us])
        lab, over = _label_and_overlay(name, (us, med), drawn, note_identical, 5.0)
        if np.isfinite(slope):
            lab = f"{lab} (slope {slope:.2f})"
        ax.plot(us, med, label=lab, **{"markersize": 5.0, **st[name], **over})
        ax.fill_between(us, lo, hi, color=c, alpha=0.2, lw=0)
        ax.scatter(x, y, s=6, color=c, alpha=0.5, marker=st[name]["marker"])
        if fit and np.isfinite(slope):
            xx = np.geomspace(us.min(), us.max(), 20)
            ax.plot(xx, np.exp(b) * xx ** slope, ls=":", color=c, lw=1)
    _finish_loglog(ax, xlabel, ylabel)
    return slopes


def _finish_loglog(ax: Axes, xlabel: str, ylabel: str) -> None:
    """Log-log axes with labels, a grid on both scales and the legend."""
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)


def _compact(n: float) -> str:
    """1000 -> '1k', 25000 -> '25k', 2e6 -> '2M', 300 -> '300'."""
    for div, suf in ((1e6, "M"), (1e3, "k")):
        if abs(n) >= div:
            return f"{n / div:.3g}{suf}"
    return f"{n:.3g}"


def plot_accuracy_vs_cost(ax: Axes,
                          data: Mapping[str, tuple[ArrayLike, ArrayLike, ArrayLike]], *,
                          xlabel: str = "median time per step (us)",
                          ylabel: str = "landmark RMSE (m)",
                          colours: Mapping[str, tuple] | None = None,
                          styles: Mapping[str, Style] | None = None,
                          annotate: bool = True, note_identical: bool = True) -> Axes:
    """Accuracy against cost: landmark RMSE against per-step time, log-log.

    One point per method and map size (the median over the entries of that size,
    e.g. seeds), a line joining the sizes of one method in increasing size, each
    point annotated with its size ``M``. Down and to the left is better.

    Parameters
    ----------
    data : mapping of name to (step_time_us, rmse_m, sizes)
        Arrays of equal shape ``(n,)``: per-step time in microseconds, landmark
        RMSE in m, map size M (landmarks). Entries with a non-finite or
        non-positive value are left out (failed or stopped runs).
    xlabel, ylabel : str
        Axis labels.
    colours, styles : mapping, optional
        As in :func:`plot_series`.
    annotate : bool
        Write ``M=<size>`` beside each point (not repeated for a method whose
        points are identical to an earlier one's).
    note_identical : bool
        Label a method whose points equal an earlier one's "(identical to X)".
    """
    st = _styles_for(list(data), colours, styles)
    drawn: list = []
    for name, (t_us, rmse, sizes) in data.items():
        size, tx, ry = _per_size(sizes, t_us, rmse)
        if not len(size):
            continue
        lab, over = _label_and_overlay(name, (tx, ry), drawn, note_identical, 6.0)
        ax.plot(tx, ry, label=lab, lw=1.2, **{"markersize": 6.0, **st[name], **over})
        if annotate and not over:  # an identical series' sizes are already written
            for xi, yi, si in zip(tx, ry, size, strict=True):
                ax.annotate(f"M={_compact(si)}", (xi, yi), xytext=(4, 4),
                            textcoords="offset points", fontsize="x-small",
                            color=st[name]["color"])
    _finish_loglog(ax, xlabel, ylabel)
    return ax


def plot_anchor_sweep(ax: Axes, data: Mapping[str, tuple[ArrayLike, ArrayLike]], *,
                      ylabel: str = "landmark RMSE (m)",
                      xlabel: str = "number of anchors K",
                      logy: bool = False, colours: Mapping[str, tuple] | None = None,
                      styles: Mapping[str, Style] | None = None,
                      note_identical: bool = True) -> Axes:
    """Accuracy against the number of anchors, log x.

    Parameters
    ----------
    data : mapping of name to (K, value)
        ``K`` anchor counts and the value reached (e.g. landmark RMSE in m, or
        P(true cell)); several values per K (seeds) are summarised by the median
        line and a min-max band.
    ylabel, xlabel : str
        Axis labels (give the unit of the value).
    logy : bool
        Log y axis as well.
    colours, styles : mapping, optional
        As in :func:`plot_series`.
    note_identical : bool
        Label a method whose medians equal an earlier one's "(identical to X)".
    """
    st = _styles_for(list(data), colours, styles)
    drawn: list = []
    vals = []
    for name, (K, v) in data.items():
        K = np.asarray(K, dtype=float)
        v = np.asarray(v, dtype=float)
        if K.shape != v.shape:
            raise ValueError(f"{name}: K {K.shape} and values {v.shape} differ in shape")
        ok = np.isfinite(K) & (K > 0) & np.isfinite(v) & (v > 0 if logy else True)
        K, v = K[ok], v[ok]
        if not len(K):
            continue
        uk = np.unique(K)
        med = np.array([np.median(v[K == u]) for u in uk])
        lo = np.array([v[K == u].min() for u in uk])
        hi = np.array([v[K == u].max() for u in uk])
        vals.append(v)
        lab, over = _label_and_overlay(name, (uk, med), drawn, note_identical, 6.0)
        ax.plot(uk, med, label=lab, lw=1.2, **{"markersize": 6.0, **st[name], **over})
        if len(v) > len(uk):
            ax.fill_between(uk, lo, hi, color=st[name]["color"], alpha=0.2, lw=0)
    ax.set_xscale("log")
    if logy:
        _limit_log_axis(ax, vals)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return ax
