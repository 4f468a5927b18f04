"""The report's figures: data in, :class:`matplotlib.figure.Figure` out.

Every function takes plain arrays (the ``trajectory.npz`` fields of docs/CONTRACTS.md)
and returns a new Figure; nothing touches pyplot or its global state, so figures can be
made in any thread or process. :func:`to_svg` serialises a Figure to standalone SVG text
(vector, with labels as SVG text), :func:`lighten` strips what neither a browser nor
WeasyPrint needs from it, and :func:`svg_data_uri` wraps it for an ``<img>`` that works
offline in a browser and in WeasyPrint alike. :func:`render_svg` does all three from a
figure function's name and arguments, so it can run in a worker process.

Lines are drawn from at most :data:`MAX_POINTS` samples (:func:`thin`): a figure is a few
hundred points wide, and the first and last sample and each bucket's minimum and maximum
are always kept, so start, end and extrema are drawn where they are. No markers are
drawn per sample and nothing is rasterised.

A *trace* is a pair ``(label, arrays)`` where ``arrays`` maps the contract's names
(``t``, ``tracker``, ``target``, ``est_error``, ``P``, ...) to numpy arrays.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import io
import math
import re
import types
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn, not when the report starts
    from matplotlib.figure import Figure

MAX_POINTS = 400

# smallest alpha first: blue dashed, red dash-dot, black solid, as in the paper's figures
STYLES = [
    {"color": "#1f4e9c", "linestyle": "--"},
    {"color": "#c0392b", "linestyle": "-."},
    {"color": "#111111", "linestyle": "-"},
    {"color": "#2e8b57", "linestyle": ":"},
    {"color": "#8e44ad", "linestyle": (0, (5, 1, 1, 1, 1, 1))},
]
METRIC_COLOURS = {"O1": "#1f4e9c", "O2": "#c0392b", "O3": "#2e8b57"}
TARGET_COLOUR = "#e67e22"
TRUTH_COLOUR = "#9aa5b1"  # the true state under an estimate: a wide light line, any style on top

Trace = tuple[str, Mapping[str, np.ndarray]]


def style(i: int) -> dict:
    """Line colour and dash of the i-th trace (cycled)."""
    return dict(STYLES[i % len(STYLES)])


def thin(*columns, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of the samples worth drawing of equally long ``columns`` (sorted, unique).

    All indices when there are at most ``max_points`` samples; otherwise the first and the
    last, and in each of about ``max_points / (2 * len(columns))`` equal buckets the
    minimum and the maximum of every column, plus both sides of every NaN gap (a gap in a
    log plot stays a gap). A line through these samples has the same start, end, extrema
    and envelope as the full line at any resolution a report figure has.
    """
    cols = [np.asarray(c, dtype=float).reshape(len(c), -1) for c in columns]
    n = len(cols[0]) if cols else 0
    if n <= max_points:
        return np.arange(n)
    cols = np.concatenate(cols, axis=1)
    buckets = max(1, (max_points - 2) // (2 * cols.shape[1]))
    size = math.ceil(n / buckets)
    buckets = math.ceil(n / size)
    keep = [np.array([0, n - 1])]
    offsets = np.arange(buckets) * size
    for v in cols.T:
        w = np.full(buckets * size, np.nan)
        w[:n] = v
        w = w.reshape(buckets, size)
        finite = np.isfinite(w)
        some = finite.any(axis=1)
        lo = np.where(finite, w, np.inf).argmin(axis=1) + offsets
        hi = np.where(finite, w, -np.inf).argmax(axis=1) + offsets
        keep += [lo[some], hi[some]]
        edges = np.flatnonzero(np.diff(np.isfinite(v)))
        keep += [edges, edges + 1]
    return np.unique(np.concatenate(keep))


def _figure(width: float, height: float, **margins) -> Figure:
    """A Figure with fixed margins (constrained layout would double the drawing time)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    adjust = {"left": 0.11, "right": 0.97, "bottom": 0.1, "top": 0.93, "hspace": 0.3,
              "wspace": 0.28}
    fig.subplots_adjust(**(adjust | margins))
    return fig


def paths_figure(traces: Sequence[Trace], title: str | None = None) -> Figure:
    """Planar paths of the tracker per alpha and the target's path (the paper's Figs. 1-8).

    Start of each path is a circle, end a square; a static target is a star, a moving
    target a thick orange line from a hollow to a filled star. Axes are equal.
    """
    fig = _figure(6.4, 5.0, left=0.1, bottom=0.1, top=0.95)
    ax = fig.add_subplot()
    target_drawn = False
    for i, (label, tr) in enumerate(traces):
        p = np.asarray(tr["tracker"])
        st = style(i)
        k = thin(p[:, 0], p[:, 1])
        ax.plot(p[k, 0], p[k, 1], lw=1.6, label=label, **st)
        ax.plot(*p[0], "o", color=st["color"], ms=6, mfc="white")
        ax.plot(*p[-1], "s", color=st["color"], ms=6)
        if not target_drawn and "target" in tr:
            g = np.asarray(tr["target"])
            if np.ptp(g, axis=0).max() > 1e-9:
                k = thin(g[:, 0], g[:, 1])
                ax.plot(g[k, 0], g[k, 1], color=TARGET_COLOUR, lw=3.5, alpha=0.55, label="target")
                ax.plot(*g[0], "*", color=TARGET_COLOUR, ms=13, mfc="white")
                ax.plot(*g[-1], "*", color=TARGET_COLOUR, ms=13)
            else:
                ax.plot(*g[0], "*", color=TARGET_COLOUR, ms=15, label="target (static)")
            target_drawn = True
    ax.plot([], [], "o", color="0.3", mfc="white", label="start")
    ax.plot([], [], "s", color="0.3", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def two_sigma(P: np.ndarray) -> np.ndarray:
    """``2 sqrt(trace P)``: twice the RMS of the position-error norm the EKF believes in."""
    P = np.asarray(P)
    return 2.0 * np.sqrt(np.clip(np.trace(P, axis1=-2, axis2=-1), 0.0, None))


def errors_figure(traces: Sequence[Trace]) -> Figure:
    """Estimation error with the EKF's bound ``2 sqrt(tr P)`` (top) and tracking error (bottom)."""
    fig = _figure(6.4, 4.6, top=0.94, bottom=0.11, hspace=0.28)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for i, (label, tr) in enumerate(traces):
        st = style(i)
        t = np.asarray(tr["t"], dtype=float)
        e = np.asarray(tr["est_error"], dtype=float)
        k = thin(e)
        top.plot(t[k], e[k], lw=1.3, label=label, **st)
        if "P_pos" in tr:  # the position block of P (P itself is over every state)
            b = two_sigma(tr["P_pos"])
            k = thin(b)
            # one polygon: the bound, then back along zero (two corners, not a second line)
            top.fill(np.r_[t[k], t[-1], t[0]], np.r_[b[k], 0.0, 0.0], color=st["color"],
                     alpha=0.10, lw=0)
            top.plot(t[k], b[k], color=st["color"], lw=0.8, alpha=0.7)
        d = np.asarray(tr["track_error"], dtype=float)
        k = thin(d)
        bottom.plot(t[k], d[k], lw=1.3, label=label, **st)
    # WeasyPrint draws a combining circumflex (U+0302) in SVG text as a dotted-circle
    # placeholder and misplaces a mathtext accent in rotated text: this figure's text
    # goes into the SVG as outlines (see to_svg), which every renderer draws alike
    top.set_ylabel(r"$\|p - \hat{p}\|$ (m)")
    fig.text_as_paths = True
    top.set_title("estimation error; shaded: EKF bound 2√tr P", fontsize=9)
    bottom.set_ylabel("‖τₑ‖ (m)")
    bottom.set_title("tracking error", fontsize=9)
    bottom.set_xlabel("t (s)")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    top.legend(fontsize=8, loc="upper right")
    return fig


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def _log_label(v, _pos=None) -> str:
    """``10⁻³`` for a power of ten, else ``%g``: plain text, no mathtext (much faster to draw,
    and one SVG text node per label)."""
    if not np.isfinite(v) or v <= 0:
        return ""
    e = np.log10(v)
    if abs(e - round(e)) < 1e-9:
        return "10" + str(int(round(e))).translate(_SUPERSCRIPT)
    return f"{v:g}"


def _log_axis(ax) -> None:
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(_log_label))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _positive(a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return np.where(a > 0, a, np.nan)


def observability_figure(traces: Sequence[Trace]) -> Figure:
    """The three metrics along the path and the rank margin sigma_min(O_p).

    Panels: ``C^-1 = -O1``, ``det(O_p)^2 = -O2`` (log), ``tr P`` (the O3 cost, log) and
    ``sigma_min(O_p)`` at the true state (log; zero means O_p lost rank).
    """
    fig = _figure(6.4, 5.0, left=0.1, top=0.94, hspace=0.25, wspace=0.3)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    panels = [("C⁻¹ = −O₁", lambda tr: -np.asarray(tr["O1"]), False),
              ("det(Oₚ)² = −O₂", lambda tr: _positive(-np.asarray(tr["O2"])), True),
              ("tr P  (O₃)", lambda tr: _positive(np.trace(tr["P_pos"], axis1=1, axis2=2)),
               True),
              ("σ_min(Oₚ)", lambda tr: _positive(tr["sigma_min"]), True)]
    units = ["C⁻¹ (1)", "det(Oₚ)² (m⁴/s²)", "tr P (m²)", "σ_min (m, m/s rows)"]
    needed = {0: "O1", 1: "O2", 2: "P_pos", 3: "sigma_min"}
    for k, (ax, (name, get, log)) in enumerate(zip(axes, panels)):
        for i, (label, tr) in enumerate(traces):
            if needed[k] in tr:
                y = np.asarray(get(tr), dtype=float)
                j = thin(y)
                ax.plot(np.asarray(tr["t"])[j], y[j], lw=1.2, label=label, **style(i))
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(units[k], fontsize=8)
        if log and ax.lines:
            _log_axis(ax)
        ax.grid(alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("t (s)")
    axes[0].legend(fontsize=7, loc="best")
    return fig


def inputs_figure(traces: Sequence[Trace], input_names: Sequence[str] | None = None) -> Figure:
    """Applied inputs (held over each step) against their bounds ``u_lo``, ``u_hi`` (grey)."""
    m = max(np.asarray(tr["u"]).shape[1] for _, tr in traces)
    names = list(input_names or []) + [f"u{j + 1}" for j in range(m)]
    height = 1.0 + 1.4 * m
    fig = _figure(6.4, height, top=1 - 0.35 / height, bottom=0.5 / height, left=0.12)
    axes = np.atleast_1d(fig.subplots(m, 1, sharex=True))
    for i, (label, tr) in enumerate(traces):
        u = np.asarray(tr["u"], dtype=float)
        t = np.asarray(tr["t"], dtype=float)[: u.shape[0] + 1]
        for j in range(u.shape[1]):
            if u.shape[0] <= MAX_POINTS:
                axes[j].stairs(u[:, j], t[: u.shape[0] + 1], lw=1.2, label=label,
                               baseline=None, **style(i))
            else:  # held values of the kept steps, so each bucket's extremes stay drawn
                k = thin(u[:, j])
                axes[j].plot(np.r_[t[k], t[-1]], np.r_[u[k, j], u[k[-1], j]], lw=1.2,
                             label=label, drawstyle="steps-post", **style(i))
    first = traces[0][1]
    for j, ax in enumerate(axes):
        for key in ("u_lo", "u_hi"):
            if key in first and j < len(first[key]) and np.isfinite(first[key][j]):
                ax.axhline(first[key][j], color="0.45", lw=1.0, ls=(0, (4, 2)))
        ax.set_ylabel(names[j])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title("inputs; grey dashed: bounds", fontsize=9)
    return fig


_OFFSETS = [(5, 4), (5, -11), (-36, 4), (-36, -11), (5, 13), (-36, 13), (5, -20),
            (-36, -20), (-15, 14), (-15, -22)]  # label offsets tried, points


def place_labels(ax, items, fontsize: float = 7) -> list:
    """Annotate ``items`` = ``[(x, y, text, colour)]`` so labels collide as little as possible.

    Greedy: each label takes the first offset of :data:`_OFFSETS` whose box overlaps no
    label placed before and no marker; if every offset collides, the one with the least
    overlap. Boxes are estimated from the font size (no renderer needed), in pixels of
    the axes' current limits, so set the limits first. Returns the annotations.
    """
    scale = ax.figure.dpi / 72.0
    char_w, h = 0.62 * fontsize * scale, 1.2 * fontsize * scale
    marks = [ax.transData.transform((x, y)) for x, y, _t, _c in items]
    boxes = [(mx - 4 * scale, my - 4 * scale, mx + 4 * scale, my + 4 * scale) for mx, my in marks]

    def overlap(a, b):
        w = min(a[2], b[2]) - max(a[0], b[0])
        v = min(a[3], b[3]) - max(a[1], b[1])
        return max(w, 0) * max(v, 0)
    frame = ax.get_window_extent() if hasattr(ax, "get_window_extent") else None
    frame = ax.bbox if frame is None else frame

    def outside(box):  # area of the label beyond the axes (clipped at the figure's edge)
        inside = overlap(box, (frame.x0, frame.y0, frame.x1, frame.y1))
        return (box[2] - box[0]) * (box[3] - box[1]) - inside
    out = []
    for (x, y, text, colour), (mx, my) in zip(items, marks):
        w = char_w * len(text)
        best, best_cost = None, None
        for dx, dy in _OFFSETS:
            x0, y0 = mx + dx * scale, my + dy * scale
            box = (x0, y0, x0 + w, y0 + h)
            cost = sum(overlap(box, b) for b in boxes) + 3 * outside(box)
            if best_cost is None or cost < best_cost:
                best, best_cost = ((dx, dy), box), cost
            if cost == 0:
                break
        (dx, dy), box = best
        boxes.append(box)
        out.append(ax.annotate(text, (x, y), textcoords="offset points", xytext=(dx, dy),
                               fontsize=fontsize, color=colour))
    return out


def _limits(values, pad: float = 0.08) -> tuple:
    lo, hi = float(min(values)), float(max(values))
    span = hi - lo if hi > lo else max(abs(hi), 1.0) * 0.2
    return max(0.0, lo - pad * span), hi + pad * span


def tradeoff_figure(ours: Mapping[str, Sequence[tuple]],
                    paper: Mapping[str, Sequence[tuple]] | None = None,
                    title: str | None = None, far: float = 4.0) -> Figure:
    """Mean tracking error against mean estimation error: one point per alpha, one curve per metric.

    Parameters
    ----------
    ours, paper : mapping metric -> sequence of (alpha, mean estimation error, mean tracking error)
        Points with a ``None`` coordinate are skipped. The paper's points are hollow
        markers joined by a thin dotted line, ours filled markers on a solid line.
    far : float
        A paper point more than ``far`` times the next largest value on either axis (the
        paper's diverged Table VI run at 16.5, 11.2 m) would squash the rest: the main
        panel then leaves it out, and a second, small panel shows the full extent with
        the main panel's view outlined (an inset beside the axes, covering no data).
    """
    curves = []
    for source, filled, ls in ((paper or {}, False, ":"), (ours, True, "-")):
        for metric, pts in source.items():
            pts = sorted((a, e, t) for a, e, t in pts if e is not None and t is not None)
            if pts:
                curves.append((metric, filled, ls, pts))
    ours_pts = {(e, t) for _m, f, _l, pts in curves if f for _a, e, t in pts}
    all_pts = [(e, t) for _m, _f, _l, pts in curves for _a, e, t in pts]
    near = list(all_pts)
    while len(near) > 2:  # drop the paper's outliers, one at a time, largest first
        worst = None
        for axis in (0, 1):
            v = sorted(near, key=lambda p, axis=axis: p[axis])
            if v[-1] not in ours_pts and v[-1][axis] > far * max(v[-2][axis], 1e-12):
                worst = v[-1]
        if worst is None:
            break
        near.remove(worst)
    zoom = len(near) < len(all_pts)
    if zoom:
        fig = _figure(7.6, 4.4, left=0.1, bottom=0.12, right=0.97, wspace=0.28)
        gs = fig.add_gridspec(1, 2, width_ratios=[3.0, 1.25])
        ax, full = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    else:
        fig = _figure(6.0, 4.4, left=0.12, bottom=0.12)
        ax, full = fig.add_subplot(), None
    labels = []
    for metric, filled, ls, pts in curves:
        colour = METRIC_COLOURS.get(metric, "0.3")
        a, e, t = (np.array(v, dtype=float) for v in zip(*pts))
        who = "ours" if filled else "paper"
        for target in (ax, full):
            if target is not None:
                target.plot(e, t, ls=ls, marker="o", color=colour,
                            mfc=colour if filled else "white", lw=1.4 if filled else 0.9,
                            label=f"{metric} ({who})", ms=5 if target is ax else 3.5)
        labels += [(ei, ti, f"α={ai:g}", colour) for ai, ei, ti in zip(a, e, t)
                   if (ei, ti) in near]
    if near:
        ax.set_xlim(*_limits([e for e, _t in near]))
        ax.set_ylim(*_limits([t for _e, t in near]))
    place_labels(ax, labels)
    ax.set_xlabel("mean estimation error (m)")
    ax.set_ylabel("mean tracking error (m)")
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7, loc="best", framealpha=0.85)
    if full is not None:
        from matplotlib.patches import Rectangle

        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        full.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.3", lw=0.8,
                                 ls="--"))
        full.set_xlim(*_limits([e for e, _t in all_pts] + [0.0]))
        full.set_ylim(*_limits([t for _e, t in all_pts] + [0.0]))
        far_pts = [p for p in all_pts if p not in near]
        place_labels(full, [(e, t, f"({e:.3g}, {t:.3g})", "0.25") for e, t in far_pts],
                     fontsize=6)
        full.set_title("full extent (dashed: left panel)", fontsize=8)
        full.set_xlabel("estimation (m)", fontsize=8)
        full.set_ylabel("tracking (m)", fontsize=8)
        full.tick_params(labelsize=7)
        full.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def _ci_err(points, mean: str, ci: str) -> np.ndarray:
    """Asymmetric error bars ``[[below], [above]]`` from ``[lo, hi]`` intervals (0 if absent)."""
    lo, hi = [], []
    for p in points:
        m, c = p[mean], p.get(ci) or [None, None]
        lo.append(m - c[0] if c[0] is not None and np.isfinite(c[0]) else 0.0)
        hi.append(c[1] - m if c[1] is not None and np.isfinite(c[1]) else 0.0)
    return np.clip(np.array([lo, hi], dtype=float), 0.0, None)


def front_figure(fronts: Mapping[str, Sequence[Mapping]], overall: Sequence | None = None,
                 best: tuple | None = None, title: str | None = None) -> Figure:
    """Trade-off fronts of one scenario: mean tracking error against mean estimation error.

    Parameters
    ----------
    fronts : mapping metric -> sequence of sweep points
        ``sweep.json`` ``points`` entries (``alpha``, ``tracking_mean``, ``tracking_ci95``,
        ``estimation_mean``, ``estimation_ci95``, ``pareto``); points without runs are
        skipped. One curve per metric through its alphas, each point labelled with its
        alpha, 95 % intervals as error bars in both directions; points Pareto-optimal
        within their metric are filled, the others hollow.
    overall : sequence of (metric, alpha), optional
        Points Pareto-optimal over all metrics of the scenario: drawn with a black ring.
    best : (metric, alpha), optional
        The recommended point: a large black square around it.
    """
    fig = _figure(6.4, 4.8, left=0.12, bottom=0.11, top=0.93)
    ax = fig.add_subplot()
    overall = {(m, float(a)) for m, a in overall or []}
    labels = []
    for metric, pts in fronts.items():
        pts = sorted((p for p in pts if p.get("runs") and p.get("tracking_mean") is not None
                      and p.get("estimation_mean") is not None), key=lambda p: p["alpha"])
        if not pts:
            continue
        colour = METRIC_COLOURS.get(metric, "0.3")
        e = np.array([p["estimation_mean"] for p in pts], dtype=float)
        t = np.array([p["tracking_mean"] for p in pts], dtype=float)
        ax.errorbar(e, t, xerr=_ci_err(pts, "estimation_mean", "estimation_ci95"),
                    yerr=_ci_err(pts, "tracking_mean", "tracking_ci95"), color=colour,
                    lw=1.3, elinewidth=0.7, capsize=2, label=metric, marker="none")
        par = np.array([bool(p.get("pareto")) for p in pts])
        ax.plot(e[par], t[par], "o", color=colour, ms=6, ls="none")
        ax.plot(e[~par], t[~par], "o", color=colour, mfc="white", ms=6, ls="none")
        for p, ei, ti in zip(pts, e, t):
            labels.append((ei, ti, f"{p['alpha']:g}", colour))
            if (metric, float(p["alpha"])) in overall:
                ax.plot(ei, ti, "o", mfc="none", mec="black", mew=1.1, ms=10)
            if best is not None and (metric, float(p["alpha"])) == (best[0], float(best[1])):
                ax.plot(ei, ti, "s", mfc="none", mec="black", mew=1.6, ms=15)
    if labels:
        ax.autoscale_view()
        ax.set_xlim(ax.get_xlim())
        ax.set_ylim(ax.get_ylim())
        place_labels(ax, labels)
    if ax.lines:
        ax.plot([], [], "o", color="0.3", label="Pareto-optimal within its metric")
        ax.plot([], [], "o", color="0.3", mfc="white", label="dominated within its metric")
        if overall:
            ax.plot([], [], "o", mfc="none", mec="black", ms=10, label="Pareto-optimal overall")
        if best is not None:
            ax.plot([], [], "s", mfc="none", mec="black", mew=1.6, ms=12, label="recommended")
        ax.legend(fontsize=7, loc="best", framealpha=0.85)
    ax.set_xlabel("mean estimation error (m)")
    ax.set_ylabel("mean tracking error (m)")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def _level(v) -> str:
    return "default" if v is None else f"{v:g}"


def divergence_figure(cells: Sequence[Mapping], title: str | None = None) -> Figure:
    """Heat map of the fraction of runs whose EKF diverged over alpha x initial range.

    Parameters
    ----------
    cells : sequence of mappings
        ``sweep.json`` ``divergence_map`` entries (``alpha``, ``initial_range``,
        ``range_std``, ``runs``, ``divergence_fraction``). One panel per range-noise level;
        each cell is annotated with its percentage ("–" where no run finished). Colours
        come in 10 % steps, so the colour bar is vector too (nothing is rasterised).
    """
    from matplotlib.colors import BoundaryNorm

    noises = sorted({c.get("range_std") for c in cells}, key=lambda v: -1 if v is None else v)
    alphas = sorted({float(c["alpha"]) for c in cells})
    ranges = sorted({c.get("initial_range") for c in cells}, key=lambda v: -1 if v is None else v)
    k = max(1, len(noises))
    fig = _figure(max(6.4, min(3.4 * k + 1.2, 10.0)), 1.6 + 0.45 * max(len(ranges), 2), left=0.1,
                  right=0.88, bottom=0.2, top=0.85, wspace=0.15)
    axes = np.atleast_1d(fig.subplots(1, k, sharey=True, squeeze=False)[0])
    norm = BoundaryNorm(np.linspace(0.0, 1.0, 11), 256)
    mesh = None
    for ax, sd in zip(axes, noises):
        z = np.full((len(ranges), len(alphas)), np.nan)
        for c in cells:
            if c.get("range_std") == sd and c.get("divergence_fraction") is not None:
                z[ranges.index(c.get("initial_range")), alphas.index(float(c["alpha"]))] = \
                    c["divergence_fraction"]
        mesh = ax.pcolormesh(np.arange(len(alphas) + 1) - 0.5, np.arange(len(ranges) + 1) - 0.5,
                             np.ma.masked_invalid(z), cmap="Reds", norm=norm,
                             edgecolors="white", linewidth=0.6)
        for i in range(len(ranges)):
            for j in range(len(alphas)):
                v = z[i, j]
                ax.text(j, i, "–" if not np.isfinite(v) else f"{100 * v:.0f}", ha="center",
                        va="center", fontsize=7, color="white" if v > 0.6 else "black")
        ax.set_xticks(range(len(alphas)), [f"{a:g}" for a in alphas], fontsize=7)
        ax.set_xlabel("α (1)")
        ax.set_title(f"range noise {_level(sd)} m" if sd is not None else "default range noise",
                     fontsize=9)
    axes[0].set_yticks(range(len(ranges)), [_level(r) for r in ranges], fontsize=7)
    axes[0].set_ylabel("initial range (m)")
    if mesh is not None:
        cax = fig.add_axes([0.9, 0.2, 0.015, 0.65])
        bar = fig.colorbar(mesh, cax=cax, ticks=[0, 0.5, 1.0])
        bar.set_ticklabels(["0 %", "50 %", "100 %"], fontsize=7)
        bar.set_label("runs diverged", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def position_columns(tr: Mapping[str, np.ndarray]) -> list:
    """The columns of ``x_true`` that are the planar relative position: those with
    ``x_true[:, j] + target[:, i] == tracker[:, i]`` (the contract's definition of
    ``tracker``), in the order of ``tracker``'s columns; ``[0, 1]`` if none match."""
    X = np.asarray(tr.get("x_true"), dtype=float)
    g, p = np.asarray(tr.get("target"), dtype=float), np.asarray(tr.get("tracker"), dtype=float)
    if X.ndim != 2 or g.shape != p.shape or g.ndim != 2 or len(X) != len(g):
        return [0, 1]
    out = []
    for i in range(p.shape[1]):
        d = np.abs(X + g[:, i:i + 1] - p[:, i:i + 1]).max(axis=0)
        scale = 1e-9 * max(1.0, float(np.nanmax(np.abs(p[:, i]))))
        j = int(np.argmin(d))
        if not d[j] <= scale or j in out:
            return [0, 1]
        out.append(j)
    return out


def estimate_layout(tr: Mapping[str, np.ndarray]) -> dict | None:
    """How a run's estimate is stored: ``{"columns", "x_est", "P"}`` with ``columns`` the
    ``x_true`` columns estimated, ``x_est`` (K+1, len(columns)) and ``P`` (K+1, c, c).

    By shape: ``x_est`` of one column per state with ``P`` (K+1, n, n) is the full
    estimate; a two-column ``x_est`` with 2 x 2 ``P`` is the planar position
    (:func:`position_columns`). None when the arrays fit neither.
    """
    X, Z, P = (np.asarray(tr.get(k)) if tr.get(k) is not None else None
               for k in ("x_true", "x_est", "P"))
    if X is None or Z is None or X.ndim != 2 or Z.ndim != 2 or len(Z) != len(X):
        return None
    n = X.shape[1]
    if Z.shape[1] == n and n != 2:
        cols = list(range(n))
    elif Z.shape[1] == 2:
        cols = position_columns(tr) if n != 2 else [0, 1]
    else:
        return None
    c = len(cols)
    if P is None or P.shape != (len(X), c, c):
        P = np.full((len(X), c, c), np.nan)
    return {"columns": cols, "x_est": np.asarray(Z, dtype=float), "P": np.asarray(P, float)}


def position_covariance(tr: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """The planar position block of a run's ``P`` (2 x 2 per step): ``P_pos`` as the run
    recorded it, else from the layout of ``x_est`` and ``P``."""
    if tr.get("P_pos") is not None:
        return np.asarray(tr["P_pos"], dtype=float)
    lay = estimate_layout(tr)
    if lay is None:
        return None
    if len(lay["columns"]) == 2:
        return lay["P"]
    idx = position_columns(tr)
    return lay["P"][:, idx][:, :, idx]


def trajectory_figure(traces: Sequence[Trace], depth: int | None = None,
                      depth_label: str | None = None) -> Figure:
    """The vehicle's path and the target's in the plane (one trace per alpha), and, when
    the model has a depth-like position state (column ``depth`` of ``x_true``), that
    state over time beside it; equal axes, start a circle, end a square."""
    wide = depth is not None
    fig = _figure(9.6 if wide else 6.4, 4.6, left=0.08 if wide else 0.1, bottom=0.11,
                  top=0.93, wspace=0.3)
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1]}) if wide \
        else [fig.add_subplot()]
    ax = axes[0]
    target_drawn = False
    for i, (label, tr) in enumerate(traces):
        st = style(i)
        p = np.asarray(tr["tracker"], dtype=float)
        k = thin(p[:, 0], p[:, 1])
        ax.plot(p[k, 0], p[k, 1], lw=1.5, label=f"vehicle, {label}", **st)
        ax.plot(*p[0], "o", color=st["color"], ms=5, mfc="white")
        ax.plot(*p[-1], "s", color=st["color"], ms=5)
        g = np.asarray(tr["target"], dtype=float)
        if not target_drawn:
            if np.ptp(g, axis=0).max() > 1e-9:
                k = thin(g[:, 0], g[:, 1])
                ax.plot(g[k, 0], g[k, 1], color=TARGET_COLOUR, lw=3.2, alpha=0.55,
                        label="target")
                ax.plot(*g[-1], "*", color=TARGET_COLOUR, ms=12)
            else:
                ax.plot(*g[0], "*", color=TARGET_COLOUR, ms=14, label="target (static)")
            target_drawn = True
        if wide:
            X = np.asarray(tr["x_true"], dtype=float)
            t = np.asarray(tr["t"], dtype=float)
            k = thin(X[:, depth])
            axes[1].plot(t[k], X[k, depth], lw=1.4, label=label, **st)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", framealpha=0.85)
    ax.set_title("path in the plane", fontsize=9)
    if wide:
        axes[1].set_xlabel("t (s)")
        axes[1].set_ylabel(depth_label or "depth")
        axes[1].invert_yaxis()
        axes[1].grid(alpha=0.3)
        axes[1].set_title("depth relative to the target (down)", fontsize=9)
    return fig


def estimates_figure(traces: Sequence[Trace], names: Sequence[str],
                     units: Mapping[str, str] | None = None) -> Figure:
    """Every estimated state against the truth, one column per trace (alpha): the true
    state (a wide grey line), the EKF's estimate (colour) and its band ``estimate ± 2 sqrt(P_jj)``
    (shaded). The states drawn are those the run's arrays estimate
    (:func:`estimate_layout`: all of them, or the planar position)."""
    lays = [(label, tr, estimate_layout(tr)) for label, tr in traces]
    lays = [x for x in lays if x[2] is not None]
    cols = max((len(lay["columns"]) for _l, _t, lay in lays), default=0)
    if not lays or not cols:
        fig = _figure(6.4, 1.5)
        fig.text(0.5, 0.5, "no estimate recorded", ha="center", va="center")
        return fig
    rows = max(len(lay["columns"]) for _l, _t, lay in lays)
    k = len(lays)
    height = 0.7 + 1.25 * rows
    fig = _figure(min(3.3 * k + 1.0, 10.0) if k > 1 else 6.4, height, left=0.12 if k == 1
                  else 0.09, right=0.98, top=1 - 0.45 / height, bottom=0.45 / height,
                  hspace=0.45, wspace=0.28)
    axes = np.atleast_2d(fig.subplots(rows, k, sharex="col", squeeze=False))
    units = dict(units or {})
    for c, (label, tr, lay) in enumerate(lays):
        X = np.asarray(tr["x_true"], dtype=float)
        t = np.asarray(tr["t"], dtype=float)
        Z, P = lay["x_est"], lay["P"]
        st = style(c)
        for r, j in enumerate(lay["columns"]):
            ax = axes[r, c]
            sd = 2.0 * np.sqrt(np.clip(P[:, r, r], 0.0, None))
            lo, hi = Z[:, r] - sd, Z[:, r] + sd
            idx = thin(X[:, j], Z[:, r], lo, hi)
            if np.isfinite(sd).any():
                ax.fill_between(t[idx], lo[idx], hi[idx], color=st["color"], alpha=0.18, lw=0)
            ax.plot(t[idx], X[idx, j], color=TRUTH_COLOUR, lw=2.4, alpha=0.8)
            ax.plot(t[idx], Z[idx, r], color=st["color"], lw=1.1,
                    linestyle=st["linestyle"])
            name = names[j] if j < len(names) else f"x{j + 1}"
            ax.set_ylabel(f"{name}" + (f" ({units[name]})" if units.get(name) else ""),
                          fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(label, fontsize=9)
        for r in range(len(lay["columns"]), rows):
            axes[r, c].set_visible(False)
        axes[len(lay["columns"]) - 1, c].set_xlabel("t (s)", fontsize=8)
    axes[0, 0].plot([], [], color=TRUTH_COLOUR, lw=2.4, alpha=0.8, label="truth")
    axes[0, 0].plot([], [], color=style(0)["color"], label="estimate")
    axes[0, 0].fill_between([], [], [], color="0.5", alpha=0.25, label="± 2σ (from P)")
    axes[0, 0].legend(fontsize=6, loc="best", framealpha=0.85)
    return fig


def to_svg(fig: Figure, salt: str) -> str:
    """Standalone SVG text of ``fig``; ``salt`` makes its internal ids reproducible and unique.

    Text stays ``<text>`` (``svg.fonttype = "none"``, DejaVu Sans first): smaller files,
    selectable labels, and both browsers and WeasyPrint draw it with the system font. A
    figure with ``text_as_paths = True`` (one whose labels need accents) gets outlines.
    """
    import matplotlib

    buf = io.StringIO()
    fonttype = "path" if getattr(fig, "text_as_paths", False) else "none"
    with matplotlib.rc_context({"svg.hashsalt": salt, "svg.fonttype": fonttype,
                                "font.family": ["DejaVu Sans", "sans-serif"]}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


# what matplotlib's SVG never holds: a cached figure holding any of it is drawn again (the
# SVG is embedded in the report and exported beside it: the cache must not carry markup)
_SVG_UNSAFE = re.compile(
    r"<\s*(?:script|foreignObject|iframe|object|embed|audio|video|animate\w*|set|a|"
    r"handler|listener)\b|\son\w+\s*=|javascript:|@import|url\(\s*['\"]?(?!#)|"
    r"<!ENTITY|<!DOCTYPE[^>]*\[", re.IGNORECASE)
_SVG_HREF = re.compile(r"""\bhref\s*=\s*(?:"([^"]*)"|'([^']*)'|([^\s>]+))""", re.IGNORECASE)


def safe_svg(svg) -> bool:
    """True for one SVG document of shapes, text and styles, whose links are to its own
    ``#ids`` or embedded PNGs: what matplotlib writes (the math cache's test is
    stricter: ziamath writes no ``<use>``)."""
    if not isinstance(svg, str):
        return False
    s = svg.strip()
    if s.count("<svg") != 1 or not s.endswith("</svg>") or _SVG_UNSAFE.search(s):
        return False
    return all(("".join(m)).startswith(("#", "data:image/png;base64,"))
               for m in _SVG_HREF.findall(s))


def svg_data_uri(svg: str) -> str:
    """``data:image/svg+xml;base64,...``: an image source that needs no file and no network."""
    return "data:image/svg+xml;base64," + base64.b64encode(svg.encode("utf-8")).decode("ascii")


SVG_NS, XLINK_NS = "http://www.w3.org/2000/svg", "http://www.w3.org/1999/xlink"
ET.register_namespace("xlink", XLINK_NS)
# CSS properties matplotlib writes in style="" that are also SVG presentation attributes
PRESENTATION = frozenset((
    "fill", "fill-opacity", "fill-rule", "stroke", "stroke-width", "stroke-opacity",
    "stroke-linecap", "stroke-linejoin", "stroke-miterlimit", "stroke-dasharray",
    "stroke-dashoffset", "opacity", "font-size", "font-family", "font-style", "font-weight",
    "font-variant", "font-stretch", "text-anchor", "dominant-baseline", "clip-path"))
_LONG = re.compile(r"(-?\d+\.\d\d)\d+")
_ROUNDED = ("d", "points", "x", "y", "width", "height", "transform")
_ROOT_STYLE = re.compile(r"\*\s*\{([^}]*)\}")


def _attributes(style: str) -> dict | None:
    """``"a: b; c: d"`` as ``{a: b, c: d}``, or None if any property is not a presentation one."""
    out = {}
    for part in style.split(";"):
        if not part.strip():
            continue
        name, sep, value = part.partition(":")
        name = name.strip()
        if not sep or name not in PRESENTATION:
            return None
        out[name] = value.strip()
    return out


def lighten(svg: str) -> str:
    """The same drawing in fewer, smaller SVG nodes (what WeasyPrint's time grows with).

    Drops the metadata block, unwraps groups that only carry an ``id``, turns ``style``
    attributes into presentation attributes (the CSS parse of each is WeasyPrint's most
    expensive step per node), moves the global ``* {...}`` rule onto the root as inherited
    attributes, and rounds coordinates to 0.01 pt. Browsers and WeasyPrint draw the
    result identically.
    """
    root = ET.fromstring(svg.encode("utf-8"))
    g, q = f"{{{SVG_NS}}}g", f"{{{SVG_NS}}}"
    for el in root.findall(f"{q}metadata"):
        root.remove(el)
    for defs in root.findall(f"{q}defs"):
        for st in defs.findall(f"{q}style"):
            m = _ROOT_STYLE.search(st.text or "")
            attrs = _attributes(m.group(1)) if m else None
            if attrs is not None and _ROOT_STYLE.sub("", st.text or "").strip() == "":
                for k, v in attrs.items():
                    root.set(k, v)
                defs.remove(st)
        if len(defs) == 0:
            root.remove(defs)

    def walk(el):
        kids = []
        for ch in el:
            walk(ch)
            if ch.tag == g and set(ch.attrib) <= {"id"} and not (ch.text or "").strip():
                kids.extend(ch)
            else:
                kids.append(ch)
        el[:] = kids
        style = el.get("style")
        if style is not None:
            attrs = _attributes(style)
            if attrs is not None:
                del el.attrib["style"]
                for k, v in attrs.items():
                    el.set(k, v)
        for k in _ROUNDED:
            v = el.get(k)
            if v is not None:
                el.set(k, " ".join(_LONG.sub(r"\1", v).split()))

    walk(root)
    for el in root.iter():  # plain tag names under one xmlns (ElementTree cannot do
        if el.tag.startswith(q):  # a default namespace with unqualified attributes)
            el.tag = el.tag[len(q):]
    root.set("xmlns", SVG_NS)
    return ET.tostring(root, encoding="unicode")


LAYOUT_TABLES = ("GSUB", "GPOS", "GDEF", "MATH")
"""OpenType layout tables (substitution, positioning, glyph classes, math layout), left out
of the fonts a figure's PDF embeds (:func:`to_pdf`)."""


@contextlib.contextmanager
def _subsets_without_layout():
    """matplotlib's Type 42 font subsets without :data:`LAYOUT_TABLES`.

    A PDF places glyphs by their ids and never reads a font's substitution or positioning
    tables (matplotlib has laid the text out with the whole font before it subsets), but
    fontTools decompiles them to subset them: two thirds of a figure's subsetting time
    (0.12 s against 0.05 s a font on DejaVu Sans). Where matplotlib's PDF backend does not
    reach fontTools as ``_backend_pdf_ps.subset`` (another version), nothing changes.
    """
    from matplotlib.backends import _backend_pdf_ps as pdf_ps

    fonttools = getattr(pdf_ps, "subset", None)
    if fonttools is None or not hasattr(fonttools, "Options"):
        yield
        return

    class Options(fonttools.Options):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.drop_tables = [*self.drop_tables, *LAYOUT_TABLES]

    proxy = types.SimpleNamespace(**{k: getattr(fonttools, k) for k in dir(fonttools)
                                     if not k.startswith("__")})
    proxy.Options = Options
    pdf_ps.subset = proxy
    try:
        yield
    finally:
        pdf_ps.subset = fonttools


def to_pdf(fig: Figure) -> bytes:
    """A vector PDF of ``fig`` (fonts embedded as Type 42 subsets without their layout
    tables, :func:`_subsets_without_layout`; reproducible: no date)."""
    import matplotlib

    buf = io.BytesIO()
    with matplotlib.rc_context({"pdf.fonttype": 42,
                                "font.family": ["DejaVu Sans", "sans-serif"]}), \
            _subsets_without_layout():
        fig.savefig(buf, format="pdf", metadata={"CreationDate": None, "ModDate": None})
    return buf.getvalue()


def _drawn(kind: str, args: tuple, kwargs: dict | None) -> Figure:
    import matplotlib

    # titles at a fixed height: otherwise matplotlib lays out every axis's ticks once more
    # to see whether any stands above the axes (none of ours does; a good part of a figure)
    with matplotlib.rc_context({"axes.titley": 1.0}):
        return FIGURES[kind](*args, **(kwargs or {}))


KEEP_FIGURES = 64
"""Figures a process keeps, once their SVG is drawn, for the export PDF asked for next
(:func:`render_svg` ``keep``, :func:`render_pdf` ``salt``; a render in one process,
``jobs = 1``): the PDF is then written without building and drawing the figure again, 0.16
s of the 0.45 s a figure's export took (the same bytes: tests/test_report_caches.py). About
2 MB each; the oldest goes first."""

_KEPT: collections.OrderedDict = collections.OrderedDict()  # salt -> Figure


def render_svg(kind: str, args: tuple = (), kwargs: dict | None = None,
               salt: str = "fig", keep: bool = False) -> str:
    """SVG text of ``kind(*args, **kwargs)`` (a figure function of this module), lightened.
    A plain function of picklable arguments, so report figures can be drawn in worker
    processes. ``keep``: hold the figure (by ``salt``, :data:`KEEP_FIGURES`) for
    :func:`render_pdf` in this process."""
    fig = _drawn(kind, args, kwargs)
    svg = to_svg(fig, salt=salt)
    if keep:
        _KEPT[salt] = fig
        while len(_KEPT) > KEEP_FIGURES:
            _KEPT.popitem(last=False)
    if not getattr(fig, "text_as_paths", False):  # lighten would space out glyph outlines
        svg = lighten(svg)
    return svg


def render_pdf(kind: str, args: tuple = (), kwargs: dict | None = None,
               salt: str | None = None) -> str:
    """The same figure as :func:`render_svg`'s, as a base64-encoded vector PDF
    (:func:`to_pdf`; for ``OUT/figures/``): the figure kept by ``salt`` when this process
    drew its SVG, else drawn here."""
    fig = _KEPT.pop(salt, None) if salt is not None else None
    if fig is None:
        fig = _drawn(kind, args, kwargs)
    return base64.b64encode(to_pdf(fig)).decode("ascii")


def forget_kept() -> None:
    """Drop the figures :func:`render_svg` kept (a render's end: what no PDF asked for)."""
    _KEPT.clear()


FIGURES = {f.__name__: f for f in (paths_figure, errors_figure, observability_figure,
                                   inputs_figure, tradeoff_figure, front_figure,
                                   divergence_figure, trajectory_figure, estimates_figure)}
