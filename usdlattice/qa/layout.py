"""What a contact sheet shows and from where: per-bone depth, key frames, the view.

Pure NumPy: no drawing here (see :mod:`usdlattice.qa.draw`).
"""
from __future__ import annotations

import math

import numpy as np

from usdlattice.constants import PEN_FRAME_EPS
from usdlattice.solve.body import sphere_gaps
from usdlattice.solve.timing import frame_runs

from .style import ELEVATION_DEG, LABELS_MAX, TOP_VIEW_MIN_RADII

def segment_distance(P, A, B):
    """Distance from points to segments, broadcasting, ``(...) float``
    (:func:`usdlattice.solve.body.segment_distance` without the closest parameter)."""
    from usdlattice.solve.body import segment_distance as _segment_distance

    P, A, B = (np.asarray(x, dtype=float) for x in (P, A, B))
    return _segment_distance(P, A, B)[0]


def bone_penetration(points, bones, body_radius, centers, radii):
    """Penetration depth of each bone capsule into the deepest sphere.

    ``depth = max(0, r_s + body_radius - dist(segment, centre))``, maximised over
    the visible spheres (radius > 0).

    Parameters
    ----------
    points : (F,J,3) float
    bones : (B,2) int
    body_radius : float
    centers : (F,S,3) float
    radii : (F,S) float

    Returns
    -------
    depth : (F,B) float
        Meters, 0 where no sphere is touched.
    """
    gap = sphere_gaps(points, bones, centers, radii, body_radius)
    if gap.shape[2] == 0:
        return np.zeros(gap.shape[:2])
    return np.maximum(0.0, -gap.min(axis=2))


def clearance(qa) -> np.ndarray:
    """Smallest gap between the source body and any visible sphere per frame.

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    c : (F,) float
        Meters (negative when penetrating); ``+inf`` where no sphere is visible.
    """
    gap = sphere_gaps(qa.source, qa.bones, qa.centers, qa.radii, qa.body_radius)
    if gap.shape[1] == 0 or gap.shape[2] == 0:
        return np.full(len(qa.times), np.inf)
    return gap.min(axis=(1, 2))


def labelled_obstacles(qa, f) -> list:
    """The obstacles (:meth:`QAData.obstacle_groups`) a panel of frame ``f`` names, in the
    order they are placed: all of them up to :data:`~usdlattice.qa.style.LABELS_MAX`, by
    number; beyond, the ones nearest the source or the result body at ``f``, nearest
    first (50 spheres' names had covered the panels)."""
    groups = qa.obstacle_groups()
    if not groups.size or len(np.unique(groups)) <= LABELS_MAX:
        return sorted(set(int(g) for g in groups))
    gaps = [sphere_gaps(np.asarray(P[f:f + 1], float), qa.bones, qa.centers[f:f + 1],
                        qa.radii[f:f + 1], qa.body_radius)[0] for P in (qa.source, qa.result)]
    gap = np.min([g.min(axis=0) if g.shape[0] else np.full(g.shape[1], np.inf)
                  for g in gaps], axis=0)                       # (S,) per sphere
    gap = np.where(np.asarray(qa.radii[f]) > 0, gap, np.inf)
    near = {}
    for s in np.argsort(gap, kind="stable"):
        if not np.isfinite(gap[s]):
            break
        near.setdefault(int(groups[s]), float(gap[s]))
        if len(near) == LABELS_MAX:
            break
    return list(near)


def deepest_contact(qa):
    """Point of the source body nearest the sphere it penetrates most deeply.

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    p : (3,) float or None
        On the bone axis, at the frame ``argmax(qa.pen_before)``; ``None`` when
        nothing penetrates.
    """
    f = int(np.argmax(qa.pen_before))
    pos = np.asarray(qa.source[f], float)[None]
    gap = sphere_gaps(pos, qa.bones, qa.centers[f:f + 1], qa.radii[f:f + 1], qa.body_radius)[0]
    if gap.size == 0 or not np.isfinite(gap).any() or gap.min() >= 0:
        return None
    b, s = np.unravel_index(int(np.argmin(gap)), gap.shape)
    A, B = pos[0, qa.bones[b, 0]], pos[0, qa.bones[b, 1]]
    c = np.asarray(qa.centers[f, s], float)
    AB = B - A
    t = float(np.clip((c - A) @ AB / max(AB @ AB, 1e-12), 0.0, 1.0))
    return A + t * AB


def contacts(qa) -> int:
    """How many contacts the source has: runs of frames deeper than
    :data:`~usdlattice.constants.PEN_FRAME_EPS`."""
    return len(frame_runs(np.asarray(qa.pen_before, float) > PEN_FRAME_EPS))


def key_frames(qa) -> list:
    """Frames worth showing: contact start, deepest penetration, contact end, the result's
    deepest frame, idle.

    A contact is a run of frames whose source penetration exceeds
    :data:`~usdlattice.constants.PEN_FRAME_EPS`; the one shown is the run holding the
    deepest frame, its start and end labelled "deepest contact's" where the source has
    more than one (:func:`contacts` counts them; one from the first frame, or to the
    last, says so). When the source never penetrates,
    the closest approach takes the place of the deepest frame. Where the result still
    penetrates and its deepest frame is not shown yet, that frame is shown too ("deepest
    left in the result": a best effort's worst frame). The idle frame is the one with
    the largest clearance to every sphere (ties: the farthest in time from the deepest
    frame); where the body meets a sphere on every frame it is labelled the least contact
    instead.

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    frames : list of (int, str)
        Frame indices in time order with a short label, 1 to 5 entries.
    """
    pen = np.asarray(qa.pen_before, dtype=float)
    F = len(pen)
    if F == 0:
        raise ValueError("QAData has no frames")
    clr = clearance(qa)
    picks = []
    deep = int(np.argmax(pen))
    if pen[deep] > PEN_FRAME_EPS:
        runs = frame_runs(pen > PEN_FRAME_EPS)
        f0, f1 = next((int(r[0]), int(r[-1])) for r in runs if r[0] <= deep <= r[-1])
        of = "deepest contact's " if len(runs) > 1 else "contact "
        start = "in contact from the first frame" if f0 == 0 else of + "start"
        end = "in contact to the last frame" if f1 == F - 1 else of + "end"
        picks += [(f0, start), (deep, "deepest penetration"), (f1, end)]
    elif np.isfinite(clr).any():
        deep = int(np.argmin(clr))
        picks.append((deep, "closest approach"))
    else:
        deep = F // 2
        picks.append((deep, "middle"))
    after = np.asarray(qa.pen_after, dtype=float)
    if after.size == F and F:
        worst = int(np.argmax(after))
        if after[worst] > PEN_FRAME_EPS and worst not in {p[0] for p in picks}:
            picks.append((worst, "deepest left in the result"))
    finite = np.where(np.isfinite(clr), clr, 1e30)
    order = np.lexsort((-np.abs(np.arange(F) - deep), -finite))
    # where the body meets an obstacle on every frame, no frame is idle: the one farthest
    # from them is the least contact
    picks.append((int(order[0]), "idle (far from obstacles)" if finite[order[0]] > 0 else
                  "least contact (in an obstacle on every frame)"))
    for f, lab in ((0, "first frame"), (F - 1, "last frame"), (F // 2, "middle")):
        if len({p[0] for p in picks}) >= min(3, F):
            break
        picks.append((f, lab))
    merged = {}
    for f, lab in picks:
        if f in merged:
            if lab not in merged[f] and not lab.startswith(("idle", "least contact")):
                merged[f] = merged[f] + " / " + lab
        else:
            merged[f] = lab
    return sorted(merged.items())[:5]


def frames_from_times(qa, frames) -> list:
    """The frames nearest the time codes ``frames``; a time outside the clip (by more
    than one frame) is refused (:class:`usdlattice.errors.SettingsError`)."""
    from usdlattice.errors import SettingsError

    times = np.asarray(qa.times, dtype=float)
    step = float(np.median(np.diff(times))) if times.size > 1 else 1.0
    out = []
    for t in frames:
        if not (times[0] - step <= float(t) <= times[-1] + step):
            raise SettingsError(f"--frame {float(t):g}: outside the clip's times "
                                f"{times[0]:g}-{times[-1]:g}")
        f = int(np.argmin(np.abs(times - float(t))))
        if f not in [o[0] for o in out]:
            out.append((f, ""))
    if not out:
        raise ValueError("frames is empty")
    return out


def view_basis(qa):
    """Fixed, up-axis-aware camera axes for a whole motion.

    The camera looks horizontally (then tilted down by :data:`ELEVATION_DEG`) at
    right angles to the main travel direction, so the travel goes left to right on
    screen. Travel is the horizontal displacement of the joints' centroid from the
    first to the last frame, or its main horizontal spread when the body stays in
    place (under 0.3 m), or the first horizontal stage axis.

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    right, up, forward : (3,) float
        Unit screen right, screen up (tilted up axis) and viewing direction.
    """
    U = np.zeros(3)
    U[qa.up] = 1.0
    hor = [a for a in range(3) if a != qa.up]
    c = np.asarray(qa.source, dtype=float).mean(axis=1)   # (F,3) centroid
    c = c - (c @ U)[:, None] * U
    T = c[-1] - c[0]
    if np.linalg.norm(T) < 0.3:                           # in place: main spread, if any
        X = c - c.mean(axis=0)
        w, v = np.linalg.eigh(X.T @ X / len(X))
        T = np.zeros(3)
        if w[-1] > 0.15 ** 2:
            T = v[:, -1]
            s = T @ (c[-1] - c[0])
            if abs(s) < 1e-9:
                s = T[np.argmax(np.abs(T))]
            T = T if s > 0 else -T
    if np.linalg.norm(T) < 1e-9:
        T = np.zeros(3)
        T[hor[0]] = 1.0
    T = T - (T @ U) * U
    T /= np.linalg.norm(T)
    D = np.cross(U, T)                       # horizontal view direction, T on screen-right
    e = math.radians(ELEVATION_DEG)
    fwd = math.cos(e) * D - math.sin(e) * U  # look slightly down
    up = np.cross(T, fwd)
    up /= np.linalg.norm(up)
    return T, up, fwd


def path_move(qa):
    """The pelvis and how far the result moves it in the ground plane, per frame.

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    hips : int
        The pelvis (:func:`usdlattice.solve.path.hips_joint` of the body's joints).
    move : (F,) float
        Horizontal distance between the result's pelvis and the source's (m).
    """
    from usdlattice.solve.path import hips_joint

    J = np.asarray(qa.source).shape[1]
    in_body = np.zeros(J, bool)
    b = np.asarray(qa.bones, np.int64).reshape(-1, 2)
    in_body[b.ravel()] = True
    hips = hips_joint(np.asarray(qa.parents, np.int64), in_body)
    d = np.asarray(qa.result, float)[:, hips] - np.asarray(qa.source, float)[:, hips]
    d[:, qa.up] = 0.0
    return hips, np.linalg.norm(d, axis=-1)


def shows_top_view(qa) -> bool:
    """Whether the sheet adds a view from above: the result moves the pelvis in the ground
    plane by more than :data:`~usdlattice.qa.style.TOP_VIEW_MIN_RADII` body radii (a path
    detour, a stance stepped aside), which the views across the travel cannot show."""
    F = len(qa.times)
    if F == 0 or np.asarray(qa.source).size == 0:
        return False
    return float(path_move(qa)[1].max()) > TOP_VIEW_MIN_RADII * float(qa.body_radius)


def motion_box(qa):
    """Axis-aligned box of the source and result bodies over all frames, with the ground.

    Returns
    -------
    lo, hi : (3,) float
    """
    P = np.concatenate([np.asarray(qa.source, float).reshape(-1, 3),
                        np.asarray(qa.result, float).reshape(-1, 3)])
    P = P[np.isfinite(P).all(axis=1)]
    lo = P.min(axis=0) - qa.body_radius
    hi = P.max(axis=0) + qa.body_radius
    lo[qa.up] = min(lo[qa.up], qa.ground)
    return lo, hi


class Camera:
    """Parallel projection framing a box along fixed axes.

    Parameters
    ----------
    qa : QAData
    lo, hi : (3,) float
        Box to frame.
    basis : tuple of (3,) float, optional
        ``(right, up, forward)``; default :func:`view_basis`.
    """

    def __init__(self, qa, lo, hi, basis=None, margin=1.08):
        self.right, self.up, self.fwd = basis if basis is not None else view_basis(qa)
        self.center = 0.5 * (lo + hi)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])]) - self.center
        self.half_w = float(np.abs(corners @ self.right).max()) * margin + 0.05
        self.half_h = float(np.abs(corners @ self.up).max()) * margin + 0.05
        self.diag = float(np.linalg.norm(hi - lo)) + 1.0

    def scale(self, aspect):
        """Half the viewport height in meters for a width/height ``aspect``."""
        return max(self.half_h, self.half_w / aspect)

    def apply(self, plotter, aspect):
        """Set the active renderer's camera for a viewport of width/height ``aspect``."""
        plotter.camera_position = [tuple(self.center - self.fwd * 4.0 * self.diag),
                                   tuple(self.center), tuple(self.up)]
        cam = plotter.camera
        cam.parallel_projection = True
        cam.parallel_scale = self.scale(aspect)
        cam.clipping_range = (0.5 * self.diag, 12.0 * self.diag)

    def project(self, X, w, h):
        """Pixel coordinates (x right, y down) of points ``X`` ``(n,3)`` in a w x h view."""
        s = self.scale(w / h)
        d = np.asarray(X, float).reshape(-1, 3) - self.center
        px = w / 2 + (d @ self.right) * (h / 2) / s
        py = h / 2 - (d @ self.up) * (h / 2) / s
        return np.stack([px, py], axis=1)
