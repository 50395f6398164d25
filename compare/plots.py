"""Figures of the comparison report. Every plot function takes an ``Axes`` first.

Figures are built with :class:`matplotlib.figure.Figure` (no pyplot state, the
Agg canvas), so they work headless and in worker threads; :func:`save_figure`
writes PNG and SVG.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from numpy.typing import ArrayLike, NDArray  # noqa: E402

from compare.metrics import fit_loglog  # noqa: E402
from hybrid.data import Grid  # noqa: E402

__all__ = ["new_figure", "save_figure", "covariance_ellipses", "plot_map",
           "plot_cell_distribution", "plot_series", "plot_convergence", "plot_step_times",
           "plot_scaling", "method_colours"]


def _map_axes(ax: Axes, grid: Grid | None) -> Axes:
    """Equal-aspect x/y axes, limited to the grid's rectangle when one is given."""
    if grid is not None:
        ax.set_xlim(grid.x_min, grid.x_max)
        ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    return ax


def new_figure(nrows: int = 1, ncols: int = 1, *, width: float = 6.0,
               height: float = 4.5, **kw) -> tuple[Figure, NDArray]:
    """A Figure with an ``(nrows, ncols)`` array of Axes (always 2-D)."""
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    axes = np.atleast_2d(fig.subplots(nrows, ncols, squeeze=False, **kw))
    return fig, axes


def save_figure(fig: Figure, stem: str | Path) -> list[Path]:
    """Write ``<stem>.png`` (120 dpi) and ``<stem>.svg``; returns both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext, kw in (("png", {"dpi": 120}), ("svg", {})):
        p = stem.parent / f"{stem.name}.{ext}"  # not with_suffix: stems may contain dots
        fig.savefig(p, format=ext, **kw)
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


def method_colours(names: Sequence[str]) -> dict[str, tuple]:
    """A stable colour per method name (tab10 order of first appearance)."""
    cmap = matplotlib.colormaps["tab10"]
    return {n: cmap(i % 10) for i, n in enumerate(dict.fromkeys(names))}


def covariance_ellipses(mean: ArrayLike, cov: ArrayLike, nsigma: float = 2.0,
                        n_points: int = 48) -> NDArray[np.float64]:
    """Outlines of ``nsigma`` covariance ellipses.

    Parameters
    ----------
    mean : array_like, shape (n, 2)
    cov : array_like, shape (n, 2, 2)
        Symmetric PSD (negative eigenvalues are clipped to 0).

    Returns
    -------
    ndarray, shape (n, n_points, 2)
        ``mean + nsigma * V sqrt(L) (cos t, sin t)``.
    """
    m = np.asarray(mean, dtype=float)
    c = np.asarray(cov, dtype=float)
    w, V = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    A = V * np.sqrt(np.clip(w, 0.0, None))[..., None, :]            # (n, 2, 2)
    t = np.linspace(0.0, 2 * np.pi, n_points)
    circle = np.stack([np.cos(t), np.sin(t)])                        # (2, p)
    return m[:, None, :] + nsigma * np.swapaxes(A @ circle, -1, -2)


def plot_map(ax: Axes, *, truth: ArrayLike | None = None, true_path: ArrayLike | None = None,
             path: ArrayLike | None = None, estimate: ArrayLike | None = None,
             cov: ArrayLike | None = None, argmax: ArrayLike | None = None,
             anchors: ArrayLike | None = None, nsigma: float = 2.0, colour=None,
             grid: Grid | None = None, label: str | None = None) -> Axes:
    """Map: true landmarks and path, estimated path, landmark estimates with ellipses.

    Parameters
    ----------
    truth : array_like, shape (L, 2), optional
        True landmark positions (black crosses).
    true_path, path : array_like, shape (T, 2+), optional
        True (grey) and estimated (coloured) trajectories.
    estimate : array_like, shape (n, 2), optional
        Landmark point estimates (dots).
    cov : array_like, shape (n, 2, 2), optional
        Their covariances: ``nsigma`` ellipses.
    argmax : array_like, shape (n, 2), optional
        Discrete methods: the most probable cell centre (squares).
    anchors : array_like, shape (K, 2), optional
        Anchor positions (triangles).
    grid : Grid, optional
        Drawn as faint cell lines and used for the axis limits.
    """
    if grid is not None and grid.nx * grid.ny <= 2500:
        ax.vlines(grid.edges_x, grid.y_min, grid.y_max, colors="0.9", linewidths=0.5)
        ax.hlines(grid.edges_y, grid.x_min, grid.x_max, colors="0.9", linewidths=0.5)
    if true_path is not None:
        tp = np.asarray(true_path)
        ax.plot(tp[:, 0], tp[:, 1], color="0.6", lw=1.0, label="true path")
    if path is not None:
        p = np.asarray(path)
        ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.0, alpha=0.8,
                label=f"{label} path" if label else "estimated path")
    if truth is not None:
        t = np.asarray(truth)
        ax.scatter(t[:, 0], t[:, 1], marker="x", color="k", s=40, label="true landmarks",
                   zorder=4)
    if anchors is not None and len(anchors):
        a = np.asarray(anchors)
        ax.scatter(a[:, 0], a[:, 1], marker="^", color="k", s=60, label="anchors", zorder=4)
    if estimate is not None and len(estimate):
        e = np.asarray(estimate)
        ax.scatter(e[:, 0], e[:, 1], s=14, color=colour, zorder=5,
                   label=f"{label} estimate" if label else "estimate")
        if cov is not None:
            c = np.asarray(cov)
            ok = np.isfinite(c).all((1, 2)) & np.isfinite(e).all(1)
            if ok.any():
                ax.add_collection(LineCollection(covariance_ellipses(e[ok], c[ok], nsigma),
                                                 colors=[colour or "C0"], linewidths=0.8,
                                                 label=f"{nsigma:g}-sigma"))
    if argmax is not None and len(argmax):
        g = np.asarray(argmax)
        ax.scatter(g[:, 0], g[:, 1], s=30, marker="s", facecolors="none",
                   edgecolors=colour, zorder=5, label="argmax cell")
    return _map_axes(ax, grid)


def plot_cell_distribution(ax: Axes, grid: Grid, offsets: ArrayLike, cells: ArrayLike,
                           probs: ArrayLike, *, truth: ArrayLike | None = None,
                           cmap: str = "viridis") -> Axes:
    """Every landmark's distribution over map cells, summed into one image.

    Parameters
    ----------
    grid : Grid
        The map grid of the distributions.
    offsets, cells, probs : array_like
        CSR layout of :class:`hybrid.contract.CellDistribution`.
    truth : array_like, shape (n, 2), optional
        True positions (red crosses).
    """
    img = np.bincount(np.asarray(cells, dtype=np.int64), weights=np.asarray(probs, dtype=float),
                      minlength=grid.n_cells).reshape(grid.ny, grid.nx)
    mesh = ax.pcolormesh(grid.edges_x, grid.edges_y, np.ma.masked_equal(img, 0.0), cmap=cmap,
                         vmin=0.0, vmax=1.0, shading="flat")
    ax.figure.colorbar(mesh, ax=ax, label="P(cell)")
    if truth is not None and len(truth):
        t = np.asarray(truth)
        ax.scatter(t[:, 0], t[:, 1], marker="x", color="r", s=30, label="truth")
    return _map_axes(ax, grid)


def plot_series(ax: Axes, series: Mapping[str, tuple[ArrayLike, ArrayLike]], *,
                xlabel: str = "step", ylabel: str = "", logy: bool = False,
                colours: Mapping[str, tuple] | None = None,
                band: Mapping[str, tuple[ArrayLike, ArrayLike]] | None = None) -> Axes:
    """One line per method (e.g. pose error against time), optional min-max band."""
    ys = []
    for name, (x, y) in series.items():
        c = None if colours is None else colours.get(name)
        y = np.asarray(y, dtype=float)
        if logy:
            y = np.where(y > 0, y, np.nan)
        ys.append(y)
        ax.plot(np.asarray(x), y, label=name, color=c, lw=1.2)
        if band is not None and name in band:
            lo, hi = (np.asarray(b, dtype=float) for b in band[name])
            if logy:
                lo = np.where(lo > 0, lo, np.nan)
            ax.fill_between(np.asarray(x), lo, hi, color=c, alpha=0.2, lw=0)
    if logy:
        _limit_log_axis(ax, ys)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    return ax


def plot_convergence(ax: Axes, steps: ArrayLike, values: ArrayLike, *,
                     threshold: float | None = None, ids: ArrayLike | None = None,
                     ylabel: str = "landmark error", logy: bool = False) -> Axes:
    """Each landmark's error (or P(true cell)) at the checkpoints, one line per landmark.

    Parameters
    ----------
    steps : array_like, shape (S,)
    values : array_like, shape (S, n)
    threshold : float, optional
        Drawn as a dashed line.
    ids : array_like, shape (n,), optional
        Landmark ids for the legend (only when n <= 6).
    """
    v = np.asarray(values, dtype=float)
    if logy:
        v = np.where(v > 0, v, np.nan)
    s = np.asarray(steps)
    cmap = matplotlib.colormaps["tab20"]
    for k in range(v.shape[1]):
        lab = f"lm {int(ids[k])}" if ids is not None and v.shape[1] <= 6 else None
        ax.plot(s, v[:, k], lw=0.9, color=cmap(k % 20), label=lab)
    if threshold is not None:
        ax.axhline(threshold, ls="--", color="k", lw=0.8, label="threshold")
    if logy:
        _limit_log_axis(ax, [v] + ([np.array([threshold])] if threshold else []))
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="x-small", ncol=2)
    return ax


def plot_step_times(ax: Axes, times_us: Mapping[str, ArrayLike], *,
                    colours: Mapping[str, tuple] | None = None) -> Axes:
    """Distribution of per-step wall times per method (box plots, log scale)."""
    names = [n for n, t in times_us.items() if len(t)]
    data = [np.maximum(np.asarray(times_us[n], dtype=float), 1e-3) for n in names]
    if data:
        bp = ax.boxplot(data, tick_labels=names, showfliers=True, whis=(5, 95),
                        patch_artist=True, flierprops={"markersize": 2})
        for patch, n in zip(bp["boxes"], names, strict=True):
            if colours is not None and n in colours:
                patch.set_facecolor(colours[n])
                patch.set_alpha(0.5)
    ax.set_yscale("log")
    ax.set_ylabel("time per step (us)")
    ax.tick_params(axis="x", labelrotation=30)
    ax.grid(True, axis="y", alpha=0.3)
    return ax


def plot_scaling(ax: Axes, data: Mapping[str, tuple[ArrayLike, ArrayLike]], *,
                 ylabel: str = "median time per step (us)", xlabel: str = "landmarks M",
                 colours: Mapping[str, tuple] | None = None,
                 fit: bool = True) -> dict[str, float]:
    """Log-log scaling plot: per-seed points, the median per size with the min-max
    spread over seeds, and the least-squares line through all points in log-log.

    Parameters
    ----------
    data : mapping of name to (sizes, values)
        One entry per method; several values per size are Monte Carlo seeds.

    Returns
    -------
    dict of str to float
        Fitted slope per method (NaN when fewer than two sizes).
    """
    slopes = {}
    for name, (x, y) in data.items():
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
        x, y = x[ok], y[ok]
        c = None if colours is None else colours.get(name)
        slope, b, _ = fit_loglog(x, y)
        slopes[name] = slope
        if not len(x):
            continue
        us = np.unique(x)
        med = np.array([np.median(y[x == u]) for u in us])
        lo = np.array([y[x == u].min() for u in us])
        hi = np.array([y[x == u].max() for u in us])
        lab = f"{name} (slope {slope:.2f})" if np.isfinite(slope) else name
        ax.plot(us, med, "o-", color=c, label=lab, ms=4)
        ax.fill_between(us, lo, hi, color=c, alpha=0.2, lw=0)
        ax.scatter(x, y, s=6, color=c, alpha=0.5)
        if fit and np.isfinite(slope):
            xx = np.geomspace(us.min(), us.max(), 20)
            ax.plot(xx, np.exp(b) * xx ** slope, ls=":", color=c, lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    return slopes
