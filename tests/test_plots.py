"""Tests of compare.report.plots: units, visible coinciding lines, titles, map limits, files."""

from __future__ import annotations

import logging
import warnings

import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from compare.report import plots
from hybrid.data import Grid


@pytest.fixture
def strict(caplog):
    """Turn warnings into errors and fail on matplotlib log warnings (e.g. 'Ignoring
    fixed limits'), for the duration of a test."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with caplog.at_level(logging.WARNING, logger="matplotlib"):
            yield
    bad = [r.getMessage() for r in caplog.get_records("call")
           if r.name.startswith("matplotlib") and r.levelno >= logging.WARNING]
    assert not bad, bad


def _draw(fig):
    fig.canvas.draw()
    return fig


def _rng():
    return np.random.default_rng(7)


GRID = Grid(0.0, 0.0, 100.0, 100.0, 20, 20)


def _map_data():
    rng = _rng()
    truth = rng.uniform(2.0, 12.0, (6, 2))
    path = np.column_stack([rng.uniform(1.0, 13.0, (40, 2)), rng.uniform(-3, 3, 40)])
    return truth, path


# ------------------------------------------------------------------ every function draws

def test_every_plot_function_draws_without_warnings(strict, tmp_path):
    rng = _rng()
    truth, path = _map_data()
    fig, axes = plots.new_figure(3, 3, width=3.5, height=3.0)
    plots.plot_map(axes[0, 0], truth=truth, true_path=path, path=path + 0.1,
                   estimate=truth + 0.05, cov=np.tile(0.01 * np.eye(2), (6, 1, 1)),
                   argmax=truth, anchors=truth[:2], grid=GRID, colour="C0", label="hybrid")
    plots.plot_cell_distribution(axes[0, 1], GRID, [0, 2, 3], [0, 1, 25], [0.6, 0.4, 1.0],
                                 truth=[[2.0, 2.0], [27.0, 7.0]])
    x = np.arange(50)
    plots.plot_series(axes[0, 2], {"a": (x, 1.0 + x), "b": (x, 2.0 + x)}, logy=True,
                      ylabel="position error", yunit="m", band={"a": (0.5 + x, 2 + x)})
    plots.plot_convergence(axes[1, 0], x, rng.uniform(0.0, 1.0, (50, 3)), threshold=0.2,
                           ids=[1, 2, 3], logy=True)
    plots.plot_step_times(axes[1, 1], {"a": rng.uniform(1, 100, 30), "b": np.zeros(0)})
    plots.plot_scaling(axes[1, 2], {"a": ([10, 10, 100, 1000], [1.0, 1.2, 10.0, 100.0])})
    plots.plot_accuracy_vs_cost(axes[2, 0], {"a": ([1.0, 10.0], [0.5, 0.1], [100, 1000])})
    plots.plot_anchor_sweep(axes[2, 1], {"a": ([1, 4, 16], [2.0, 0.5, 0.1])}, logy=True)
    plots.plot_band(axes[2, 2], x, rng.uniform(0.1, 1.0, (5, 50)), "hybrid", logy=True)
    paths = plots.save_figure(fig, tmp_path / "all")
    assert [p.suffix for p in paths] == [".png", ".svg"]


# ------------------------------------------------------------------ units

def test_default_labels_carry_units(strict):
    fig, axes = plots.new_figure(2, 4, width=3.0, height=3.0)
    truth, path = _map_data()
    plots.plot_map(axes[0, 0], truth=truth, path=path)
    plots.plot_convergence(axes[0, 1], np.arange(4), np.ones((4, 2)))
    plots.plot_step_times(axes[0, 2], {"a": [1.0, 2.0]})
    plots.plot_scaling(axes[0, 3], {"a": ([10, 100], [1.0, 2.0])})
    plots.plot_accuracy_vs_cost(axes[1, 0], {"a": ([1.0, 10.0], [0.5, 0.1], [100, 1000])})
    plots.plot_anchor_sweep(axes[1, 1], {"a": ([1, 4], [2.0, 0.5])})
    plots.plot_band(axes[1, 2], np.arange(3), np.ones((2, 3)), "a")
    plots.plot_series(axes[1, 3], {"a": ([0, 1], [1, 2])}, ylabel="heading error",
                      yunit="rad", xlabel="time", xunit="s")
    a = axes
    assert a[0, 0].get_xlabel() == "x (m)" and a[0, 0].get_ylabel() == "y (m)"
    assert a[0, 1].get_ylabel().endswith("(m)")
    assert a[0, 2].get_ylabel().endswith("(us)")
    assert a[0, 3].get_ylabel().endswith("(us)") and "landmarks" in a[0, 3].get_xlabel()
    assert a[1, 0].get_xlabel().endswith("(us)") and a[1, 0].get_ylabel().endswith("(m)")
    assert a[1, 1].get_ylabel().endswith("(m)")
    assert a[1, 2].get_ylabel().endswith("(m)")
    assert a[1, 3].get_ylabel() == "heading error (rad)" and a[1, 3].get_xlabel() == "time (s)"


def test_with_unit():
    assert plots.with_unit("peak RSS", "MB") == "peak RSS (MB)"
    assert plots.with_unit("peak RSS (MB)", "MB") == "peak RSS (MB)"
    assert plots.with_unit("P(true cell)", None) == "P(true cell)"


# ------------------------------------------------------------------ coinciding lines

def test_method_styles_distinct_and_deterministic():
    names = [f"m{i}" for i in range(20)]
    st = plots.method_styles(names)
    pairs = {(s["marker"], s["linestyle"]) for s in st.values()}
    assert len(pairs) == 20
    assert plots.method_styles(names) == st
    assert plots.method_styles(["b", "a"])["b"]["marker"] == st["m0"]["marker"]


def _two_lines(ax):
    lines = [ln for ln in ax.get_lines() if ln.get_label() and not
             ln.get_label().startswith("_")]
    assert len(lines) == 2
    return lines


def test_identical_series_stay_visible_and_are_noted(strict):
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    x = np.arange(100)
    y = np.sqrt(x + 1.0)
    plots.plot_series(ax, {"hybrid": (x, y), "discrete_bayes": (x, y.copy())},
                      colours={"hybrid": "C0", "discrete_bayes": "C0"})
    a, b = _two_lines(ax)
    assert a.get_marker() != b.get_marker()
    assert a.get_linestyle() != b.get_linestyle()
    # marker positions are shifted, so the markers of the second line are not hidden
    assert a.get_markevery() != b.get_markevery()
    assert b.get_label() == "discrete_bayes (identical to hybrid)"
    assert a.get_label() == "hybrid"
    assert b.get_markerfacecolor() == "none"
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "discrete_bayes (identical to hybrid)" in legend


def test_different_series_are_not_noted(strict):
    fig, axes = plots.new_figure(1, 1)
    x = np.arange(10)
    plots.plot_series(axes[0, 0], {"a": (x, x + 1.0), "b": (x, x + 1.1)})
    lines = axes[0, 0].get_lines()
    assert [ln.get_label() for ln in lines] == ["a", "b"]
    assert lines[1].get_markerfacecolor() != "none"


def test_identical_scaling_and_cost_curves_noted(strict):
    fig, axes = plots.new_figure(1, 2)
    d = ([10, 100, 1000], [1.0, 3.0, 9.0])
    plots.plot_scaling(axes[0, 0], {"a": d, "b": d}, fit=False)
    labels = [ln.get_label() for ln in axes[0, 0].get_lines()]
    assert labels[1].startswith("b (identical to a)")
    c = ([1.0, 2.0], [0.3, 0.2], [100, 1000])
    plots.plot_accuracy_vs_cost(axes[0, 1], {"a": c, "b": c})
    a, b = axes[0, 1].get_lines()
    assert b.get_label() == "b (identical to a)"
    assert a.get_marker() != b.get_marker()
    # the later one is hollow and larger, so the earlier markers show inside it
    assert b.get_markerfacecolor() == "none" and a.get_markerfacecolor() != "none"
    assert b.get_markersize() > a.get_markersize()
    assert len(axes[0, 1].texts) == 2          # sizes written once, not on top of each other


# ------------------------------------------------------------------ map limits

def test_map_limits_fit_data_not_grid(strict):
    truth, path = _map_data()
    est = truth + [0.3, -0.2]
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    plots.plot_map(ax, truth=truth, true_path=path, path=path, estimate=est,
                   cov=np.tile(400.0 * np.eye(2), (6, 1, 1)),     # huge ellipses: ignored
                   grid=GRID, colour="C1", label="ekf")
    _draw(fig)
    pts = np.concatenate([truth, path[:, :2], est])
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 <= pts[:, 0].min() and x1 >= pts[:, 0].max()
    assert y0 <= pts[:, 1].min() and y1 >= pts[:, 1].max()
    # not the grid's rectangle: the data span about 12 m of a 100 m grid
    assert x1 - x0 < 30 and y1 - y0 < 30
    assert (x0, x1) != (GRID.x_min, GRID.x_max)


def test_map_without_data_falls_back_to_grid(strict):
    fig, axes = plots.new_figure(1, 1)
    plots.plot_map(axes[0, 0], grid=GRID)
    assert axes[0, 0].get_xlim() == (0.0, 100.0)


def test_map_reference_label(strict):
    truth, path = _map_data()
    fig, axes = plots.new_figure(1, 2)
    plots.plot_map(axes[0, 0], truth=truth, true_path=path, reference_label="reference")
    labels = axes[0, 0].get_legend_handles_labels()[1]
    assert "reference landmarks" in labels and "reference path" in labels
    assert not any("true" in s for s in labels)
    plots.plot_map(axes[0, 1], truth=truth, true_path=path)      # default: today's names
    assert "true landmarks" in axes[0, 1].get_legend_handles_labels()[1]


def test_cell_distribution_limits_fit_mass(strict):
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    # mass in cells 0 and 21 (5 m cells: [0,10] x [0,10]), a reference point at (12, 3)
    plots.plot_cell_distribution(ax, GRID, [0, 2], [0, 21], [0.5, 0.5], truth=[[12.0, 3.0]],
                                 reference_label="reference")
    _draw(fig)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 <= 0.0 and x1 >= 12.0 and y0 <= 0.0 and y1 >= 10.0
    assert x1 - x0 < 40 and y1 - y0 < 40
    assert ax.get_legend_handles_labels()[1] == ["reference"]


# ------------------------------------------------------------------ accuracy vs cost

def test_accuracy_vs_cost_one_line_per_method_one_point_per_size(strict):
    data = {
        # two seeds per size; the NaN entry (a stopped run) is left out
        "hybrid": ([5.0, 6.0, 8.0, 9.0, np.nan], [0.2, 0.3, 0.2, 0.25, 0.1],
                   [100, 100, 1000, 1000, 10000]),
        "ekf_slam": ([50.0, 5000.0, 500000.0], [0.05, 0.04, 0.03], [100, 1000, 10000]),
    }
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    plots.plot_accuracy_vs_cost(ax, data)
    lines = ax.get_lines()
    assert [ln.get_label() for ln in lines] == ["hybrid", "ekf_slam"]
    assert len(lines[0].get_xdata()) == 2 and len(lines[1].get_xdata()) == 3
    np.testing.assert_allclose(lines[0].get_xdata(), [5.5, 8.5])        # median per size
    np.testing.assert_allclose(lines[0].get_ydata(), [0.25, 0.225])
    texts = sorted(t.get_text() for t in ax.texts)
    assert texts == sorted(["M=100", "M=1k", "M=100", "M=1k", "M=10k"])
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"


def test_accuracy_vs_cost_shape_mismatch():
    fig, axes = plots.new_figure(1, 1)
    with pytest.raises(ValueError, match="same shape"):
        plots.plot_accuracy_vs_cost(axes[0, 0], {"a": ([1.0, 2.0], [0.1], [10, 100])})


# ------------------------------------------------------------------ anchor sweep, band

def test_anchor_sweep_medians_and_log_x(strict):
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    plots.plot_anchor_sweep(ax, {"hybrid": ([9, 9, 49, 100], [2.0, 1.0, 0.5, 0.1])})
    (ln,) = ax.get_lines()
    np.testing.assert_allclose(ln.get_xdata(), [9, 49, 100])
    np.testing.assert_allclose(ln.get_ydata(), [1.5, 0.5, 0.1])
    assert ax.get_xscale() == "log"
    assert any(isinstance(c, PolyCollection) for c in ax.collections)   # seed band


def test_band_median_and_quantiles(strict):
    rng = _rng()
    y = rng.normal(1.0, 0.2, (41, 6))
    x = np.arange(6) * 10
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    plots.plot_band(ax, x, y, "hybrid", colour="C2")
    (ln,) = ax.get_lines()
    np.testing.assert_allclose(ln.get_ydata(), np.median(y, 0))
    (band,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
    verts = band.get_paths()[0].vertices
    lo, hi = np.quantile(y, [0.1, 0.9], axis=0)
    assert np.isclose(verts[:, 1].min(), lo.min()) and np.isclose(verts[:, 1].max(), hi.max())
    assert "10-90 % of 41 runs" in band.get_label()


def test_band_from_one_run_draws_and_lists_no_band(strict):
    """One run has no spread: the median line only, and no legend entry for a band."""
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    plots.plot_band(ax, np.arange(6), np.linspace(1, 2, 6)[None], "hybrid")
    assert not [c for c in ax.collections if isinstance(c, PolyCollection)]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["hybrid (median)"]


def test_band_rejects_bad_shape():
    fig, axes = plots.new_figure(1, 1)
    with pytest.raises(ValueError, match="shape"):
        plots.plot_band(axes[0, 0], np.arange(5), np.ones((3, 4)), "a")


# ------------------------------------------------------------------ titles, files

def test_titles_wrapped_to_fit(strict, tmp_path):
    fig, axes = plots.new_figure(1, 3, width=3.0, height=3.0)
    long = ("Landmark RMSE at checkpoints (mean over seeds, min-max band) for every "
            "method of the comparison, seed 0")
    for ax in axes.ravel():
        plots.plot_series(ax, {"a": ([0, 1], [1, 2])}, ylabel="error", yunit="m")
        ax.set_title(long)
    fig.suptitle("Map: truth and final estimates, 2-sigma ellipses " * 4)
    plots.save_figure(fig, tmp_path / "titles")
    assert fig.get_layout_engine() is None or \
        type(fig.get_layout_engine()).__name__ == "PlaceHolderLayoutEngine"  # kept
    r = fig.canvas.get_renderer()
    fig_box = fig.bbox
    for ax in axes.ravel():
        tb = ax.title.get_window_extent(r)
        assert "\n" in ax.title.get_text()
        assert tb.width <= ax.get_window_extent(r).width + 1.0
        assert tb.x0 >= fig_box.x0 - 1 and tb.x1 <= fig_box.x1 + 1
        assert tb.y1 <= fig_box.y1 + 1
    sb = fig._suptitle.get_window_extent(r)
    assert sb.x0 >= fig_box.x0 - 1 and sb.x1 <= fig_box.x1 + 1 and sb.y1 <= fig_box.y1 + 1


def test_short_title_untouched_and_wrap_title():
    fig, axes = plots.new_figure(1, 1)
    axes[0, 0].set_title("Accuracy")
    assert plots.fit_titles(fig) is False  # nothing re-wrapped: no second layout pass
    assert axes[0, 0].get_title() == "Accuracy"
    assert plots.wrap_title("aaa bbb ccc", 7) == "aaa bbb\nccc"
    t = plots.set_title(axes[0, 0], "word " * 60)
    assert "\n" in t.get_text()


def test_new_figure_uses_constrained_layout():
    fig, axes = plots.new_figure(2, 3)
    assert axes.shape == (2, 3)
    assert type(fig.get_layout_engine()).__name__ == "ConstrainedLayoutEngine"


def test_save_figure_writes_png_and_svg(tmp_path):
    fig, axes = plots.new_figure(1, 1)
    plots.plot_series(axes[0, 0], {"a": ([0, 1], [1, 2])})
    png, svg = plots.save_figure(fig, tmp_path / "sub" / "fig.v1")
    assert png.name == "fig.v1.png" and svg.name == "fig.v1.svg"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<svg" in svg.read_text()[:2000]


def test_scaling_marks_where_the_budget_stopped_a_method(strict):
    fig, axes = plots.new_figure(1, 1)
    ax = axes[0, 0]
    slopes = plots.plot_scaling(
        ax, {"hybrid": ([100, 1000, 10000], [10.0, 11.0, 12.0]),
             "ekf": ([100, 1000], [5.0, 500.0])},
        stopped={"ekf": 10000, "isam2": 100})
    _draw(fig)
    labels = ax.get_legend_handles_labels()[1]
    assert "ekf: stopped by the budget at M=10k" in labels
    # a method the budget stopped at its smallest size has no points but still its line
    assert "isam2: stopped by the budget at M=100" in labels
    vlines = [ln for ln in ax.get_lines() if "stopped by the budget" in ln.get_label()]
    assert sorted(float(ln.get_xdata()[0]) for ln in vlines) == [100.0, 10000.0]
    assert all(ln.get_linestyle() == "--" for ln in vlines)
    assert slopes["ekf"] == pytest.approx(2.0) and np.isnan(slopes["isam2"])
    fig.clf()
