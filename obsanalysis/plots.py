"""Figures of results for a notebook or a script: :meth:`SimulationResult.plot` and
:meth:`SweepResult.plot` of :mod:`obsanalysis.api`.

Each returns a :class:`ResultFigure`, a matplotlib Figure made without pyplot (no global
state: figures from several threads do not meet) that shows itself in a notebook whatever
the backend (its ``_repr_png_``), and that ``savefig`` writes like any other.
"""

from __future__ import annotations

import io

import numpy as np
from matplotlib.figure import Figure

from .errors import InputError


class ResultFigure(Figure):
    """A matplotlib Figure that a notebook displays (PNG) without pyplot."""

    def _repr_png_(self) -> bytes:
        buf = io.BytesIO()
        self.savefig(buf, format="png", bbox_inches="tight")
        return buf.getvalue()


def plot_run(r, what: tuple) -> ResultFigure:
    """The figure of :meth:`obsanalysis.api.SimulationResult.plot` (``what``: some of
    ``path``, ``errors``, ``inputs``)."""
    from .report import figures as F

    known = ("path", "errors", "inputs")
    bad = [w for w in what if w not in known]
    if bad or not what:
        raise InputError(f"what must be some of {', '.join(known)}, not {what!r}",
                         param="what")
    z = r.trajectory
    m = int(np.asarray(z["u"]).shape[1]) if "inputs" in what else 0
    rows = max(2 if "errors" in what else 1, m)
    fig = ResultFigure(figsize=(4.2 * len(what), 1.0 + 1.6 * rows), dpi=100,
                 layout="constrained")
    grid = fig.add_gridspec(rows, len(what))
    col = 0
    t = np.asarray(z["t"], dtype=float)
    if "path" in what:
        ax = fig.add_subplot(grid[:, col])
        p, g = np.asarray(z["tracker"]), np.asarray(z["target"])
        ax.plot(p[:, 0], p[:, 1], color=F.STYLES[0]["color"], label="vehicle")
        ax.plot(*p[0], "o", mfc="white", color=F.STYLES[0]["color"])
        ax.plot(g[:, 0], g[:, 1], color=F.TARGET_COLOUR, lw=3, alpha=0.6, label="target")
        ax.plot(*g[-1], "*", color=F.TARGET_COLOUR, ms=12)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(xlabel="x (m)", ylabel="y (m)", title="path")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        col += 1
    if "errors" in what:
        top = fig.add_subplot(grid[:rows // 2, col])
        bottom = fig.add_subplot(grid[rows // 2:, col], sharex=top)
        top.plot(t, z["est_error"], label="‖p − p̂‖")
        Pp = F.position_covariance(z)
        if Pp is not None:
            top.fill_between(t, 0, F.two_sigma(Pp), alpha=0.2, label="EKF 2√tr P")
        top.set(ylabel="estimation (m)", title="errors")
        top.legend(fontsize=8)
        bottom.plot(t, z["track_error"], color="black")
        bottom.set(xlabel="t (s)", ylabel="tracking (m)")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
        col += 1
    if "inputs" in what:
        u = np.asarray(z["u"], dtype=float)
        names = list(r.summary.get("config", {}).get("input_names") or [])
        names += [f"u{j + 1}" for j in range(len(names), m)]
        first = None
        for j in range(m):
            ax = fig.add_subplot(grid[j, col], sharex=first)
            first = first or ax
            ax.stairs(u[:, j], t[: len(u) + 1], baseline=None)
            for key in ("u_lo", "u_hi"):
                b = np.asarray(z.get(key, []), dtype=float)
                if j < b.size and np.isfinite(b[j]):
                    ax.axhline(b[j], color="0.5", ls="--", lw=0.8)
            ax.set_ylabel(names[j], fontsize=8)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_title("inputs (dashed: bounds)")
        if first is not None:
            ax.set_xlabel("t (s)")
    return fig


def plot_sweep(w) -> ResultFigure:
    """The figure of :meth:`obsanalysis.api.SweepResult.plot`: one panel per grid cell."""

    cells = w.cells
    fig = ResultFigure(figsize=(4.6 * min(len(cells), 3), 3.8 * ((len(cells) + 2) // 3)), dpi=100,
                 layout="constrained")
    axes = np.atleast_1d(fig.subplots((len(cells) + 2) // 3, min(len(cells), 3),
                                      squeeze=False).ravel())
    for ax, c in zip(axes, cells):
        pts = [p for p in c.get("points") or [] if p.get("runs")]
        e = np.array([p["estimation_mean"] for p in pts], dtype=float)
        t = np.array([p["tracking_mean"] for p in pts], dtype=float)

        def bars(key, mean, pts=pts):
            ci = np.array([p.get(key) or [np.nan, np.nan] for p in pts], dtype=float)
            return np.clip(np.abs(ci - mean[:, None]).T, 0, None) if len(pts) else None
        ax.errorbar(e, t, xerr=bars("estimation_ci95", e), yerr=bars("tracking_ci95", t),
                    marker="o", capsize=2, lw=1.2)
        for p, x, y in zip(pts, e, t):
            ax.annotate(f"{p['alpha']:g}", (x, y), fontsize=7, xytext=(3, 3),
                        textcoords="offset points")
        where = [f"r0 = {c['initial_range']:g} m" if c.get("initial_range") is not None
                 else "", f"σ = {c['range_std']:g} m" if c.get("range_std") is not None else ""]
        ax.set_title(f"{w.data.get('metric')}, {w.data.get('target')}"
                     + (f" ({', '.join(x for x in where if x)})" if any(where) else ""),
                     fontsize=9)
        ax.set(xlabel="mean estimation error (m)", ylabel="mean tracking error (m)")
        ax.grid(alpha=0.3)
    for ax in axes[len(cells):]:
        ax.set_visible(False)
    return fig
