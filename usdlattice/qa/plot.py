"""Penetration depth over time, before vs after (matplotlib, Agg, imported lazily).

Importing this module imports neither matplotlib nor VTK. Figures are drawn on a
:class:`matplotlib.figure.Figure` with the Agg canvas (pyplot's global state and
the user's matplotlibrc style are not used), and PNGs are saved without the
``Software`` stamp, so the same data gives the same bytes.

Obstacle activity
-----------------
A sphere is *active* at a frame when it is visible (radius > 0) and within
``r_s + body_radius + IDLE_DISTANCE`` (0.25 m beyond contact) of some bone
segment of the **source** body. Each sphere's runs of active frames are shaded in
its own colour, half a frame wide on either side.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from usdlattice.constants import IDLE_DISTANCE, PEN_FRAME_EPS
from usdlattice.errors import OutputError

#: Shading colours of the obstacles' active intervals, in sphere order (cycled).
INTERVAL_COLORS = ("#d3f9d8", "#e5dbff", "#fff3bf", "#c5f6fa", "#e9ecef", "#f3d9fa")
#: Spheres beyond this many are shaded but not listed in the legend.
LEGEND_SPHERES = 6


def _by_obstacle(runs_per_sphere, groups) -> list:
    """Per obstacle (``groups``: each sphere's), the union of its spheres' runs, in time
    order: a box's covering spheres are near the body together."""
    n = int(groups.max()) + 1 if len(groups) else 0
    if n == len(runs_per_sphere):
        return runs_per_sphere
    out = []
    for g in range(n):
        runs = sorted(r for s in np.flatnonzero(groups == g) for r in runs_per_sphere[s])
        merged = []
        for i, j in runs:
            if merged and i <= merged[-1][1] + 1:
                merged[-1] = (merged[-1][0], max(merged[-1][1], j))
            else:
                merged.append((i, j))
        out.append(merged)
    return out


def active_intervals(qa) -> list:
    """Runs of frames where each sphere is near the source body.

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    runs : list of list of (int, int)
        Per sphere, inclusive ``(first, last)`` frame index pairs, in time order.
    """
    from usdlattice.solve.body import sphere_gaps

    gap = sphere_gaps(qa.source, qa.bones, qa.centers, qa.radii, qa.body_radius)
    if gap.shape[1] == 0:
        return [[] for _ in range(gap.shape[2])]
    near = gap.min(axis=1) < IDLE_DISTANCE           # (F,S); invisible spheres are +inf
    out = []
    for s in range(near.shape[1]):
        a = np.concatenate([[False], near[:, s], [False]]).astype(np.int8)
        d = np.diff(a)
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
        out.append([(int(i), int(j)) for i, j in zip(starts, ends)])
    return out


#: Plausibility defects marked along the time axis: (key, label, colour, marker, height).
DEFECT_MARKS = (("hinge", "reversed hinge", "#7048e8", "v", 0.06),
                ("twist", "twisted limb", "#e8590c", "D", 0.11),
                ("pop", "pop", "#c2255c", "*", 0.16))


def draw_defects(ax, qa, t):
    """Mark the result's frames with a reversed hinge, a twisted limb or a pop
    (``qa.defects``) as a row of symbols each near the bottom of the plot.

    Returns
    -------
    list
        Legend handles, one per kind of defect present.
    """
    handles = []
    defects = getattr(qa, "defects", None) or {}
    for key, label, color, marker, y in DEFECT_MARKS:
        frames = np.asarray(defects.get(key, ()), dtype=np.int64)
        frames = frames[(frames >= 0) & (frames < len(t))]
        if frames.size:
            h = ax.scatter(t[frames], np.full(frames.size, y), s=28, marker=marker, color=color,
                           transform=ax.get_xaxis_transform(), zorder=5, clip_on=False,
                           label=f"{label} ({frames.size})")
            handles.append(h)
    return handles


def draw_penetration(ax, qa, marks=None, legend_fontsize=10, compact=False):
    """Draw the penetration curves on a matplotlib Axes.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    qa : QAData
    marks : sequence of int, optional
        Frame indices to mark with dotted vertical lines (the contact sheet's key
        frames).
    legend_fontsize : float
    compact : bool
        Smaller labels, for a panel of the contact sheet.
    """
    from .style import RESULT_COLOR, SOURCE_COLOR, seconds

    t = seconds(qa)
    before = 100.0 * np.asarray(qa.pen_before, dtype=float)
    after = 100.0 * np.asarray(qa.pen_after, dtype=float)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / max(float(qa.tcps or 24), 1e-9)
    handles = []
    runs_all = _by_obstacle(active_intervals(qa), qa.obstacle_groups())
    n_legend = 3 if compact else LEGEND_SPHERES
    for s, runs in enumerate(runs_all):
        col = INTERVAL_COLORS[s % len(INTERVAL_COLORS)]
        for k, (i, j) in enumerate(runs):
            h = ax.axvspan(t[i] - dt / 2, t[j] + dt / 2, color=col, alpha=0.75, lw=0, zorder=0,
                           label=f"near S{s}" if k == 0 else None)
            if k == 0 and s < n_legend:
                handles.append(h)
    lb, = ax.plot(t, before, color=SOURCE_COLOR, lw=2.0, zorder=3,
                  label="before" if compact else "before (source)")
    la, = ax.plot(t, after, color=RESULT_COLOR, lw=2.0, zorder=4,
                  label="after" if compact else "after (result)")
    lt = ax.axhline(100 * PEN_FRAME_EPS, color="#868e96", lw=1.0, ls="--", zorder=2,
                    label=f"{100 * PEN_FRAME_EPS:g} cm threshold")
    defect_handles = draw_defects(ax, qa, t)
    if marks:
        for k, f in enumerate(marks):
            ax.axvline(t[f], color="#495057", lw=1.0, ls=":", zorder=2)
            ax.text(t[f], 0.985, f" {k + 1}", transform=ax.get_xaxis_transform(), ha="left",
                    va="top", fontsize=10, weight="bold", color="#343a40")
    top = max(1.0, float(np.nanmax(before)) if before.size else 0.0,
              float(np.nanmax(after)) if after.size else 0.0)
    ax.set_ylim(-0.02 * top, top * (1.15 if compact else 1.22))
    ax.set_xlim(t[0] - dt / 2, t[-1] + dt / 2)
    fs = 11 if compact else 12
    ax.set_xlabel("time (s)", fontsize=fs)
    ax.set_ylabel("penetration (cm)", fontsize=fs)
    ax.tick_params(labelsize=fs - 1.5)
    ax.grid(True, color="#e9ecef", lw=0.8, zorder=1)
    ax.set_axisbelow(True)
    extra = sum(1 for r in runs_all if r) - len(handles)
    labels = [h.get_label() for h in [lb, la, lt] + handles + defect_handles]
    hs = [lb, la, lt] + handles + defect_handles
    if extra > 0:
        from matplotlib.patches import Patch

        more = "obstacles" if len(runs_all) < len(qa.obstacle_groups()) else "spheres"
        hs.append(Patch(color="#e9ecef", label=f"+{extra} more {more}"))
        labels.append(f"+{extra} more {more}")
    if compact:     # above the axes, leaving the plot area to the curves
        ax.legend(hs, labels, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False,
                  fontsize=legend_fontsize, ncol=min(len(hs), 7), borderaxespad=0.1,
                  handlelength=1.5, columnspacing=1.0, handletextpad=0.4)
    else:
        ax.legend(hs, labels, loc="upper center", fontsize=legend_fontsize, framealpha=0.92,
                  ncol=min(len(hs), 5), borderaxespad=0.3, handlelength=1.6, columnspacing=1.2)


def penetration_plot(qa, path, size=(1200, 520)) -> None:
    """Write a PNG of penetration depth over time, before vs after.

    The x axis is stage time in seconds (time codes on the top axis), the y axis
    the deepest penetration of the body into any sphere at that frame (cm),
    ``qa.pen_before`` vs ``qa.pen_after``. Each sphere's active intervals (see
    the module docstring) are shaded.

    Parameters
    ----------
    qa : QAData
    path : str or Path
        Output ``.png``.
    size : (2,) int
        Width and height in pixels.
    """
    import matplotlib
    import matplotlib.style
    from matplotlib.figure import Figure

    path = Path(path)
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {path.parent} does not exist")
    tcps = float(qa.tcps) if qa.tcps and qa.tcps > 0 else 24.0
    with matplotlib.style.context("default"), matplotlib.rc_context({"font.family": "DejaVu Sans"}):
        fig = Figure(figsize=(size[0] / 100.0, size[1] / 100.0), dpi=100, facecolor="white")
        ax = fig.add_axes([0.07, 0.11, 0.9, 0.66])
        draw_penetration(ax, qa)
        top = ax.secondary_xaxis("top", functions=(lambda s: s * tcps, lambda c: c / tcps))
        top.set_xlabel("time code", fontsize=11)
        top.tick_params(labelsize=10)
        title = (qa.title + ": " if qa.title else "") + "penetration depth per frame"
        fig.text(0.07, 0.965, title, ha="left", va="top", fontsize=15, weight="bold")
        fig.text(0.07, 0.90, f"deepest penetration {100 * np.max(qa.pen_before):.1f} cm before, "
                 f"{100 * np.max(qa.pen_after):.1f} cm after  ·  shaded: a sphere within "
                 f"{100 * IDLE_DISTANCE:g} cm of the source body", ha="left", va="top",
                 fontsize=11.5, color="#333333")
        try:
            fig.savefig(path, dpi=100, metadata={"Software": None})
        except OSError as e:
            raise OutputError(f"cannot write {path}: {e}") from e


def draw_top_view(ax, qa, basis, marks=None, fontsize=10):
    """Draw the motion from above on a matplotlib Axes: the pelvis' path in the source and
    the result, and the obstacles near the body, in the ground plane.

    A path detour or a stance stepped aside moves the body sideways, along the line of
    sight of the sheet's views across the travel, where it cannot be seen; from above
    it can. The horizontal axis is the travel (the body panels' screen right), the
    vertical one the body panels' viewing direction (away from their camera, up).

    Parameters
    ----------
    ax : matplotlib.axes.Axes
    qa : QAData
    basis : tuple of (3,) float
        ``(right, up, forward)`` of the body panels (:func:`usdlattice.qa.layout.view_basis`).
    marks : sequence of int, optional
        Frame indices to number on both paths (the sheet's columns).
    fontsize : float

    Returns
    -------
    move : float
        The largest horizontal move of the pelvis (m).
    """
    from .layout import path_move
    from .style import RESULT_COLOR, SOURCE_COLOR, SPHERE_COLOR

    U = np.zeros(3)
    U[qa.up] = 1.0
    T = np.asarray(basis[0], float)
    T = T - (T @ U) * U
    T /= max(np.linalg.norm(T), 1e-12)
    D = np.cross(U, T)

    def xy(X):
        X = np.asarray(X, float)
        return np.stack([X @ T, X @ D], axis=-1)

    hips, move = path_move(qa)
    src, res = xy(np.asarray(qa.source)[:, hips]), xy(np.asarray(qa.result)[:, hips])
    # framed on the frames the result moves, and as many again around them
    moved = np.flatnonzero(move > 0.02 * move.max()) if move.max() > 0 else \
        np.arange(len(move))
    n = int(moved[-1] - moved[0] + 1)
    f0, f1 = max(int(moved[0]) - n // 2, 0), int(moved[-1]) + n // 2 + 1
    pts = [src[f0:f1], res[f0:f1]]
    # the obstacles that come near the body (as the plot's shading: within IDLE_DISTANCE
    # of the source, active_intervals): each at the frame it is nearest the source
    S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
    groups = qa.obstacle_groups()
    if S:
        from usdlattice.solve.body import sphere_gaps

        gap = sphere_gaps(qa.source, qa.bones, qa.centers, qa.radii, qa.body_radius)
        gap = gap.min(axis=1) if gap.shape[1] else np.full((len(qa.times), S), np.inf)
    labelled = set()
    for s in range(S):
        f = int(np.argmin(gap[:, s]))
        if not gap[f, s] < IDLE_DISTANCE or not f0 <= f < f1:
            continue        # never near the body, or only outside the frames framed
        vis = np.asarray(qa.radii[:, s]) > 0
        C = xy(np.asarray(qa.centers)[vis, s])
        r = float(qa.radii[f, s])
        c = xy(np.asarray(qa.centers)[f, s])
        if len(C) > 1 and np.ptp(C, axis=0).max() > 0.5 * r:     # it moves: its track
            ax.plot(C[:, 0], C[:, 1], color=SPHERE_COLOR, lw=0.8, alpha=0.6, zorder=1)
        ax.add_patch(_circle(c, r, SPHERE_COLOR))
        pts.append(np.array([c - r, c + r]))
        g = int(groups[s])
        if g not in labelled and len(labelled) < 12:
            labelled.add(g)
            ax.text(c[0] + 0.72 * r, c[1] + 0.72 * r, f"S{g}", fontsize=fontsize,
                    weight="bold", color="#1d4e89", ha="left", va="bottom", zorder=6,
                    clip_on=True)
    ax.plot(src[:, 0], src[:, 1], color=SOURCE_COLOR, lw=1.6, ls="--", zorder=3,
            label="source")
    ax.plot(res[:, 0], res[:, 1], color=RESULT_COLOR, lw=2.0, zorder=4,
            label=f"result (≤ {100 * float(move.max()):.1f} cm aside)")
    for k, f in enumerate(marks or ()):
        for P, col in ((src, SOURCE_COLOR), (res, RESULT_COLOR)):
            ax.plot(P[f, 0], P[f, 1], "o", ms=4, color=col, zorder=5)
        ax.text(res[f, 0], res[f, 1], f" {k + 1}", fontsize=fontsize, weight="bold",
                color="#343a40", ha="left", va="bottom", zorder=6, clip_on=True)
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.08 * float(max(np.ptp(allp, axis=0).max(), 4 * qa.body_radius))
    lo, hi = lo - pad, hi + pad
    # one meter is as long across as along: the limits widen to the panel's own shape
    bw, bh = ax.get_position().width * ax.figure.get_figwidth(), \
        ax.get_position().height * ax.figure.get_figheight()
    half = 0.5 * (hi - lo)
    half = np.maximum(half, np.array([half[1] * bw / bh, half[0] * bh / bw]))
    mid = 0.5 * (hi + lo)
    ax.set_xlim(mid[0] - half[0], mid[0] + half[0])
    ax.set_ylim(mid[1] - half[1], mid[1] + half[1])
    ax.tick_params(labelsize=fontsize - 1)
    ax.set_xlabel("along the travel (m)", fontsize=fontsize)
    ax.set_ylabel("across (m)", fontsize=fontsize)
    ax.grid(True, color="#e9ecef", lw=0.8, zorder=0)
    ax.set_axisbelow(True)
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2, frameon=False,
              fontsize=fontsize, handlelength=1.4, borderaxespad=0.1, columnspacing=0.8,
              handletextpad=0.4)
    return float(move.max()) if move.size else 0.0


def _circle(c, r, color):
    from matplotlib.patches import Circle

    return Circle((float(c[0]), float(c[1])), r, facecolor=color, alpha=0.25,
                  edgecolor=color, lw=1.0, zorder=2)
