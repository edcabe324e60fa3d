"""QA pictures of a deformation: a contact sheet (PNG) and a before/after movie.

PyVista (VTK) is imported only inside the functions that draw, so importing this
module is cheap and pulls in neither VTK nor matplotlib. Rendering is always
off-screen; with no ``DISPLAY`` VTK uses EGL (Debian: ``libegl1``,
``libegl-mesa0``, ``libgl1-mesa-dri``) or, failing that, OSMesa (``libosmesa6``).

Everything is drawn with fixed colours, sizes, lights and camera, so rendering the
same :class:`~usdlattice.types.QAData` twice on the same machine gives the same
pixels.

Colours
-------
* Body capsules: by penetration depth of that bone into the nearest sphere,
  grey for none (< 1 mm), then yellow -> dark red up to :data:`DEPTH_MAX` (10 cm;
  deeper is drawn as 10 cm).
* Obstacles: translucent blue spheres.
* Joints that are not capsule bones: thin dark grey lines to their parents.
* Lattice: rest layer thin grey, deformed layer from light to dark blue by vertex
  displacement, constraint segments red (dot at the target), pinned vertices black.

Performance: one 1800 x 1000 sheet takes about 1 s (2 s in a fresh process,
importing VTK and matplotlib); a movie about 0.1 s per frame.
"""
from __future__ import annotations

import ctypes.util
import math
import os
from pathlib import Path

import numpy as np

from .body import sphere_gaps
from .constants import PEN_FRAME_EPS
from .errors import OutputError

#: Upper end of the body colour scale (m); deeper penetration gets the last colour.
DEPTH_MAX = 0.10
#: Depth below which a bone is drawn in the neutral "no contact" colour (m).
DEPTH_NONE = 0.001
#: Most frames a movie keeps (frames are subsampled evenly beyond this).
MOVIE_MAX_FRAMES = 120
#: Camera elevation above the horizontal (degrees).
ELEVATION_DEG = 12.0

BACKGROUND = "#ffffff"
BODY_NEUTRAL = (0.74, 0.77, 0.80)
SPHERE_COLOR = "#3a7bd5"
SPHERE_OPACITY = 0.28
LINK_COLOR = "#4d4d4d"
GROUND_COLOR = "#f0ede6"
GROUND_LINE_COLOR = "#c9c1b1"
REST_COLOR = "#9a9a9a"
CONSTRAINT_COLOR = "#d62728"
PINNED_COLOR = "#111111"
SOURCE_COLOR = "#d9480f"   # penetration curve "before" (plot)
RESULT_COLOR = "#1c7ed6"   # penetration curve "after" (plot)

_SHEET_MIN = (1600, 900)


# --------------------------------------------------------------------------- geometry
def segment_distance(P, A, B):
    """Distance from points to segments, broadcasting, ``(...) float``
    (:func:`usdlattice.body.segment_distance` without the closest parameter)."""
    from .body import segment_distance as _segment_distance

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


def seconds(qa) -> np.ndarray:
    """Stage time of every frame in seconds (``times / tcps``), ``(F,) float``."""
    tcps = float(qa.tcps) if qa.tcps and qa.tcps > 0 else 24.0
    return np.asarray(qa.times, dtype=float) / tcps


# --------------------------------------------------------------------------- key frames
def key_frames(qa) -> list:
    """Frames worth showing: contact start, deepest penetration, contact end, idle.

    The penetration interval is the run of frames around the deepest one whose
    source penetration exceeds :data:`~usdlattice.constants.PEN_FRAME_EPS`. When the
    source never penetrates, the closest approach takes the place of the deepest
    frame. The idle frame is the one with the largest clearance to every sphere
    (ties: the farthest in time from the deepest frame).

    Parameters
    ----------
    qa : QAData

    Returns
    -------
    frames : list of (int, str)
        Frame indices in time order with a short label, 1 to 4 entries.
    """
    pen = np.asarray(qa.pen_before, dtype=float)
    F = len(pen)
    if F == 0:
        raise ValueError("QAData has no frames")
    clr = clearance(qa)
    picks = []
    deep = int(np.argmax(pen))
    if pen[deep] > PEN_FRAME_EPS:
        f0 = deep
        while f0 > 0 and pen[f0 - 1] > PEN_FRAME_EPS:
            f0 -= 1
        f1 = deep
        while f1 < F - 1 and pen[f1 + 1] > PEN_FRAME_EPS:
            f1 += 1
        picks += [(f0, "contact start"), (deep, "deepest penetration"), (f1, "contact end")]
    elif np.isfinite(clr).any():
        deep = int(np.argmin(clr))
        picks.append((deep, "closest approach"))
    else:
        deep = F // 2
        picks.append((deep, "middle"))
    finite = np.where(np.isfinite(clr), clr, 1e30)
    order = np.lexsort((-np.abs(np.arange(F) - deep), -finite))
    picks.append((int(order[0]), "idle (far from obstacles)"))
    for f, lab in ((0, "first frame"), (F - 1, "last frame"), (F // 2, "middle")):
        if len({p[0] for p in picks}) >= min(3, F):
            break
        picks.append((f, lab))
    merged = {}
    for f, lab in picks:
        if f in merged:
            if lab not in merged[f] and not lab.startswith("idle"):
                merged[f] = merged[f] + " / " + lab
        else:
            merged[f] = lab
    return sorted(merged.items())[:4]


def _frames_from_times(qa, frames) -> list:
    times = np.asarray(qa.times, dtype=float)
    out = []
    for t in frames:
        f = int(np.argmin(np.abs(times - float(t))))
        if f not in [o[0] for o in out]:
            out.append((f, ""))
    if not out:
        raise ValueError("frames is empty")
    return out


# --------------------------------------------------------------------------- camera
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


class _Camera:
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


# --------------------------------------------------------------------------- colours
def depth_cmap():
    """Body colour map (matplotlib), to be used with ``Normalize(0, DEPTH_MAX * 100)`` cm."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    n = 256
    base = colormaps["YlOrRd"](np.linspace(0.18, 1.0, n))
    k = max(1, int(round(n * DEPTH_NONE / DEPTH_MAX)))
    base[:k, :3] = BODY_NEUTRAL
    return ListedColormap(base, name="usdlattice_depth")


def displacement_cmap():
    """Lattice displacement colour map (matplotlib)."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    return ListedColormap(colormaps["Blues"](np.linspace(0.3, 1.0, 256)),
                          name="usdlattice_displacement")


def _nice_ceil(x):
    """Smallest of 1, 2, 5 x 10^k not below ``x`` (x > 0)."""
    e = math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * 10 ** e >= x - 1e-12:
            return m * 10 ** e
    return 10 ** (e + 1)


def _scale_max(x):
    """Top of a colour scale for values up to ``x`` meters: a multiple of a 1-2-5 step."""
    x = max(float(x), 0.01)
    step = _nice_ceil(x / 5.0)
    return math.ceil(x / step - 1e-9) * step


def _rgb(cmap, values, vmax):
    v = np.clip(np.asarray(values, dtype=float) / vmax, 0.0, 1.0)
    return (cmap(v)[..., :3] * 255 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------- meshes
def _capsule_template(n_theta=24, n_lat=7):
    """Unit capsule pieces: points on the unit sphere, a flag for the upper half, faces."""
    th = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    rings = []
    for i in range(1, n_lat + 1):                 # lower half, equator last
        rings.append((-np.pi / 2 + np.pi / 2 * i / n_lat, False))
    for i in range(0, n_lat):                     # upper half, equator first
        rings.append((np.pi / 2 * i / n_lat, True))
    pts, top = [[0.0, 0.0, -1.0]], [False]
    for a, t in rings:
        for b in th:
            pts.append([math.cos(a) * math.cos(b), math.cos(a) * math.sin(b), math.sin(a)])
            top.append(t)
    pts.append([0.0, 0.0, 1.0])
    top.append(True)
    P = np.array(pts)
    nr = len(rings)
    faces = []
    ring = lambda r, j: 1 + r * n_theta + (j % n_theta)  # noqa: E731
    for j in range(n_theta):
        faces.append([0, ring(0, j + 1), ring(0, j)])
        faces.append([len(P) - 1, ring(nr - 1, j), ring(nr - 1, j + 1)])
        for r in range(nr - 1):
            a, b = ring(r, j), ring(r, j + 1)
            c, d = ring(r + 1, j + 1), ring(r + 1, j)
            faces += [[a, b, c], [a, c, d]]
    return P, np.array(top), np.array(faces, dtype=np.int64)


def _frames_along(d):
    """Orthonormal (u, v) completing unit directions ``d`` ``(n,3)``."""
    a = np.zeros_like(d)
    a[np.arange(len(d)), np.argmin(np.abs(d), axis=1)] = 1.0
    u = np.cross(d, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(d, u)


def _faces_vtk(tri, n_copies, n_pts):
    off = (np.arange(n_copies) * n_pts)[:, None, None]
    f = (tri[None] + off).reshape(-1, 3)
    return np.hstack([np.full((len(f), 1), 3), f]).ravel()


class _Body:
    """Capsules, parent links and obstacle spheres of one body, updated per frame."""

    def __init__(self, pv, qa, with_body=True):
        self.qa = qa
        self.bones = np.asarray(qa.bones, dtype=np.int64).reshape(-1, 2)
        if not with_body:
            self.bones = self.bones[:0]
        P0, top, tri = _capsule_template()
        self.P0, self.top = P0, top
        nb = max(1, len(self.bones))
        self.caps = pv.PolyData(np.zeros((nb * len(P0), 3)), _faces_vtk(tri, nb, len(P0)))
        self.caps.point_data["rgb"] = np.zeros((nb * len(P0), 3), np.uint8)
        S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
        self.S = S
        ns = max(1, S)
        self.spheres = pv.PolyData(np.zeros((ns * len(P0), 3)), _faces_vtk(tri, ns, len(P0)))
        bone_set = {tuple(sorted(map(int, b))) for b in self.bones}
        par = np.asarray(qa.parents, dtype=np.int64)
        self.links = np.array([(int(p), j) for j, p in enumerate(par)
                               if with_body and p >= 0
                               and tuple(sorted((int(p), j))) not in bone_set],
                              dtype=np.int64).reshape(-1, 2)
        nl = max(1, len(self.links))
        cells = np.hstack([np.full((nl, 1), 2), np.arange(2 * nl).reshape(nl, 2)]).ravel()
        self.lines = pv.PolyData(np.zeros((2 * nl, 3)), lines=cells)
        self.cmap = depth_cmap()

    def set_frame(self, pos, f):
        """Place the body ``pos`` ``(J,3)`` and the obstacles of frame ``f``."""
        qa = self.qa
        r = float(qa.body_radius)
        P0, top = self.P0, self.top
        if len(self.bones):
            A = pos[self.bones[:, 0]]
            B = pos[self.bones[:, 1]]
            d = B - A
            L = np.linalg.norm(d, axis=1)
            d = np.where(L[:, None] > 1e-9, d / np.where(L > 1e-9, L, 1.0)[:, None],
                         np.array([0.0, 0.0, 1.0]))
            u, v = _frames_along(d)
            loc = np.repeat(P0[None] * r, len(self.bones), axis=0)   # (B,n,3)
            loc[:, :, 2] += top[None, :] * L[:, None]
            W = (A[:, None, :] + loc[..., 0:1] * u[:, None] + loc[..., 1:2] * v[:, None]
                 + loc[..., 2:3] * d[:, None])
            N = (P0[None, :, 0:1] * u[:, None] + P0[None, :, 1:2] * v[:, None]
                 + P0[None, :, 2:3] * d[:, None])
            depth = bone_penetration(pos[None], self.bones, r, qa.centers[f:f + 1],
                                     qa.radii[f:f + 1])[0]
            self.caps.points = W.reshape(-1, 3)
            self.caps.point_data["Normals"] = N.reshape(-1, 3)
            self.caps.point_data.active_normals_name = "Normals"
            rgb = _rgb(self.cmap, depth, DEPTH_MAX)
            self.caps.point_data["rgb"] = np.repeat(rgb, len(P0), axis=0)
            self.caps.point_data.active_scalars_name = "rgb"
        if self.S:
            c = np.asarray(qa.centers[f], float)
            rs = np.where(np.asarray(qa.radii[f], float) > 0, qa.radii[f], 0.0)
            self.spheres.points = (c[:, None, :] + P0[None] * rs[:, None, None]).reshape(-1, 3)
            self.spheres.point_data["Normals"] = np.tile(P0, (self.S, 1))
            self.spheres.point_data.active_normals_name = "Normals"
        if len(self.links):
            self.lines.points = pos[self.links].reshape(-1, 3)

    def add_to(self, plotter):
        acts = []
        if len(self.bones):
            acts.append(plotter.add_mesh(self.caps, scalars="rgb", rgb=True, smooth_shading=True,
                                         ambient=0.25, diffuse=0.8, specular=0.15,
                                         show_scalar_bar=False, reset_camera=False))
        if self.S:
            acts.append(plotter.add_mesh(self.spheres, color=SPHERE_COLOR, opacity=SPHERE_OPACITY,
                                         smooth_shading=True, specular=0.3, reset_camera=False))
        if len(self.links):
            acts.append(plotter.add_mesh(self.lines, color=LINK_COLOR, line_width=2,
                                         reset_camera=False))
        return acts


def _ground(pv, qa, lo, hi, cam):
    """Ground plane and grid lines under the box, seen by ``cam``.

    The plane spans the box widely to the sides and towards the camera (so it fills
    the bottom of any panel) but only 1 m beyond the box away from it, so its far
    edge stays low in the picture. Grid lines run along the screen's right and depth
    directions every 0.5 m (1 m or 5 m for big scenes).
    """
    U = np.zeros(3)
    U[qa.up] = 1.0
    T = cam.right - (cam.right @ U) * U
    T /= np.linalg.norm(T)
    D = np.cross(U, T)                       # horizontal, away from the camera
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    t, d = corners @ T, corners @ D
    ext = max(t.max() - t.min(), d.max() - d.min())
    step = 0.5 if ext < 8 else (1.0 if ext < 30 else 5.0)
    m = 2.0 + 1.5 * ext
    t0, t1 = math.floor((t.min() - m) / step) * step, math.ceil((t.max() + m) / step) * step
    d0, d1 = math.floor((d.min() - m) / step) * step, math.ceil((d.max() + 1.0) / step) * step
    g = float(qa.ground)

    def pt(a, b, h):
        return a * T + b * D + h * U

    lift = 0.01                               # grid 1 cm above the plane wins the depth test
    quad = np.array([pt(t0, d0, g - lift), pt(t1, d0, g - lift), pt(t1, d1, g - lift),
                     pt(t0, d1, g - lift)])
    plane = pv.PolyData(quad, faces=np.array([4, 0, 1, 2, 3]))
    segs = [[pt(a, d0, g), pt(a, d1, g)] for a in np.arange(t0, t1 + 1e-9, step)]
    segs += [[pt(t0, b, g), pt(t1, b, g)] for b in np.arange(d0, d1 + 1e-9, step)]
    segs = np.array(segs)
    return plane, _segments(pv, segs[:, 0], segs[:, 1]), step


def _add_ground(plotter, ground):
    plane, lines, _ = ground
    a = plotter.add_mesh(plane, color=GROUND_COLOR, lighting=False, reset_camera=False)
    b = plotter.add_mesh(lines, color=GROUND_LINE_COLOR, line_width=1, lighting=False,
                         reset_camera=False)
    return [a, b]


# --------------------------------------------------------------------------- lattice
class LatticeSlice:
    """The lattice layer drawn in the lattice panel, and how to look at it.

    The layer is taken across the axis along which the lattice moves least, among
    the sheet's viewing axis (a side view, the same camera as the body panels) and
    the up axis (a top view): a deformation that pushes the body sideways, across
    the side view, is then seen in the top view rather than edge-on. Of the layers
    across that axis, the one nearest ``focus`` is drawn, or without it the one with
    the largest vertex displacement.

    Parameters
    ----------
    qa : QAData
    basis : tuple of (3,) float
        The body panels' ``(right, up, forward)`` (:func:`view_basis`).
    focus : (3,) float, optional
        A point the layer should pass through (the deepest contact).

    Attributes
    ----------
    axis : int
        Lattice axis across the layer (the viewing axis of the panel).
    view : str
        ``"side"`` or ``"top"``.
    basis : tuple of (3,) float
        Camera ``(right, up, forward)`` of the panel.
    index : int
        Layer index along ``axis``.
    coord : float
        Position of that layer along ``axis`` (rest, meters).
    rest, deformed : (a,b,3) float
        Vertex grids of the layer.
    disp : (a,b) float
        Displacement length per layer vertex (meters).
    max_disp : float
        Largest displacement over the whole lattice (meters).
    h : float
        Cell edge estimated from the rest vertices (meters).
    """

    def __init__(self, qa, basis, focus=None):
        right, up, fwd = basis
        shape = tuple(int(s) for s in qa.lattice_shape)
        V = np.asarray(qa.lattice_rest, float).reshape(shape + (3,))
        U = np.asarray(qa.lattice_deformed, float).reshape(shape + (3,))
        hor = [a for a in range(3) if a != qa.up]
        side = max(hor, key=lambda a: (abs(fwd[a]), -a))
        e = ((U - V) ** 2).reshape(-1, 3).sum(axis=0)
        top = shape[qa.up] > 1 and e[side] > e[qa.up] * 1.0001 and shape[side] > 0
        self.axis = qa.up if top else side
        self.view = "top" if top else "side"
        if top:
            Uv = np.zeros(3)
            Uv[qa.up] = 1.0
            D = np.cross(Uv, right)            # away from the side camera: top of the image
            self.basis = (right, D / np.linalg.norm(D), -Uv)
        else:
            self.basis = (right, up, fwd)
        disp = np.linalg.norm(U - V, axis=-1)
        n = shape[self.axis]
        per_layer = np.moveaxis(disp, self.axis, 0).reshape(n, -1).max(axis=1)
        self.index = int(np.argmax(per_layer)) if per_layer.max() > 0 else n // 2
        if focus is not None and np.isfinite(focus).all():
            coords = np.moveaxis(V[..., self.axis], self.axis, 0).reshape(n, -1).mean(axis=1)
            self.index = int(np.argmin(np.abs(coords - focus[self.axis])))
        self.rest = np.take(V, self.index, axis=self.axis)
        self.deformed = np.take(U, self.index, axis=self.axis)
        self.disp = np.take(disp, self.index, axis=self.axis)
        self.max_disp = float(disp.max()) if disp.size else 0.0
        self.coord = float(self.rest[..., self.axis].mean())
        steps = [np.linalg.norm(np.diff(V, axis=a), axis=-1).ravel() for a in range(3)
                 if shape[a] > 1]
        self.h = float(np.median(np.concatenate(steps))) if steps else 0.0
        self.shape = shape
        self.box = (np.minimum(V.reshape(-1, 3).min(0), U.reshape(-1, 3).min(0)),
                    np.maximum(V.reshape(-1, 3).max(0), U.reshape(-1, 3).max(0)))


def _grid(pv, P):
    """StructuredGrid from a 2D array of points ``(a,b,3)``."""
    P3 = P[:, :, None, :]
    return pv.StructuredGrid(P3[..., 0], P3[..., 1], P3[..., 2])


def _segments(pv, A, B):
    n = len(A)
    pts = np.stack([A, B], axis=1).reshape(-1, 3)
    return pv.PolyData(pts, lines=np.hstack([np.full((n, 1), 2),
                                             np.arange(2 * n).reshape(n, 2)]).ravel())


def _in_layer(sl, P):
    """Mask of points ``(n,3)`` lying in the slice's layer (within half a cell)."""
    return np.abs(P[:, sl.axis] - sl.coord) <= 0.5 * max(sl.h, 1e-6) + 1e-9


def _lattice_actors(pv, plotter, qa, sl, vmax):
    acts = []
    rest = _grid(pv, sl.rest)
    acts.append(plotter.add_mesh(rest, style="wireframe", color=REST_COLOR, line_width=1,
                                 lighting=False, reset_camera=False))
    deformed = _grid(pv, sl.deformed)
    deformed.point_data["rgb"] = _rgb(displacement_cmap(), sl.disp.ravel(order="F"), vmax)
    acts.append(plotter.add_mesh(deformed, style="wireframe", scalars="rgb", rgb=True,
                                 line_width=2, lighting=False, reset_camera=False))
    shape = sl.shape
    full = np.asarray(qa.lattice_rest, float).reshape(shape + (3,))
    box = pv.Box(bounds=(full[..., 0].min(), full[..., 0].max(), full[..., 1].min(),
                         full[..., 1].max(), full[..., 2].min(), full[..., 2].max()))
    acts.append(plotter.add_mesh(box.extract_all_edges(), color=REST_COLOR, line_width=1,
                                 lighting=False, reset_camera=False))
    cr = np.asarray(qa.constraint_rest, float).reshape(-1, 3)
    ct = np.asarray(qa.constraint_target, float).reshape(-1, 3)
    if len(cr):
        acts.append(plotter.add_mesh(_segments(pv, cr, ct), color=CONSTRAINT_COLOR, line_width=3,
                                     lighting=False, reset_camera=False))
        acts.append(plotter.add_mesh(pv.PolyData(ct), color=CONSTRAINT_COLOR, point_size=6,
                                     render_points_as_spheres=True, reset_camera=False))
    pin = np.asarray(qa.pinned, float).reshape(-1, 3)
    if len(pin):
        show = pin[_in_layer(sl, pin)]
        if len(show):
            acts.append(plotter.add_mesh(pv.PolyData(show), color=PINNED_COLOR, point_size=5,
                                         render_points_as_spheres=True, reset_camera=False))
    return acts


# --------------------------------------------------------------------------- backend
def _pyvista():
    """Import PyVista set up for off-screen rendering, or raise a clear error."""
    headless = not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")
    if headless and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
        if ctypes.util.find_library("EGL"):
            os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
        elif ctypes.util.find_library("OSMesa"):
            os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkOSOpenGLRenderWindow"
        else:
            raise OutputError(
                "cannot render without a display: neither libEGL nor libOSMesa is installed "
                "(Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri, or libosmesa6)")
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def _plotter(pv, size, shape=(1, 1)):
    p = pv.Plotter(off_screen=True, window_size=list(size), shape=shape, border=False,
                   lighting="light_kit", theme=pv.themes.DocumentTheme())
    p.set_background(BACKGROUND)
    return p


def _check_qa(qa):
    F = len(qa.times)
    src = np.asarray(qa.source)
    res = np.asarray(qa.result)
    if F == 0:
        raise ValueError("QAData has no frames")
    if src.shape != res.shape or src.ndim != 3 or src.shape[0] != F:
        raise ValueError(f"source {src.shape} and result {res.shape} must both be (F={F},J,3)")
    if len(qa.pen_before) != F or len(qa.pen_after) != F:
        raise ValueError("pen_before / pen_after must have one value per frame")


def _writable(path):
    path = Path(path)
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {path.parent} does not exist")
    return path


# --------------------------------------------------------------------------- sheet
def _fmt_cm(x):
    return f"{100.0 * float(x):.1f} cm"


def _fit(pt, text, width_px, em=0.56):
    """Font size (pt, at 100 dpi) at most ``pt`` for ``text`` to fit ``width_px``.

    ``em`` is the mean glyph width in ems (DejaVu Sans: about 0.56, bold 0.62).
    """
    return float(min(pt, 0.95 * width_px / (em * len(text) * 100.0 / 72.0)))


def _frame_caption(qa, f, sec):
    return f"frame {f}  ·  t = {float(qa.times[f]):g}  ·  {sec[f]:.2f} s"


def _label_spheres(ax, qa, f, cam, w, h):
    """Write ``S<i>`` beside every sphere visible at frame ``f`` on an image Axes."""
    S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
    for s in range(S):
        r = float(qa.radii[f, s])
        if r <= 0:
            continue
        c = np.asarray(qa.centers[f, s], float)
        x, y = cam.project(c + 0.72 * r * (cam.right + cam.up), w, h)[0]
        if 0 <= x < w - 20 and 12 <= y < h:
            ax.text(x + 2, y - 2, f"S{s}", ha="left", va="bottom", fontsize=10,
                    weight="bold", color="#1d4e89")


def contact_sheet(qa, path, frames=None, size=(1800, 1000)) -> list:
    """Write one PNG sheet comparing the source and the deformed motion.

    Layout: a title band (``qa.title``, clip length, body radius, deepest
    penetration before/after); two rows of 3D panels, *source* above *result*, one
    numbered column per key frame (see :func:`key_frames`) headed by its label,
    frame index, time code and seconds, each panel captioned with the penetration
    at that frame in cm (red above :data:`~usdlattice.constants.PEN_FRAME_EPS`);
    under them, the penetration depth over time with the key frames' numbers, and
    the lattice panel (one layer of the lattice, rest vs deformed, constraint
    segments, pinned vertices of that layer, skeleton and obstacles at the deepest
    frame; see :class:`LatticeSlice`). Colour bars on the right. Spheres are
    labelled ``S<i>`` as in the plot's legend.

    The body panels share one parallel camera (see :func:`view_basis`) framing the
    bodies over the whole motion. The lattice panel looks the same way, or from
    above when the lattice moves mostly across that view.

    Parameters
    ----------
    qa : QAData
    path : str or Path
        Output ``.png``.
    frames : sequence of float, optional
        Time codes to show (nearest frames); default: key frames.
    size : (2,) int
        Width and height in pixels, at least 1600 x 900.

    Returns
    -------
    times : list of float
        Time codes of the frames shown, in column order.
    """
    _check_qa(qa)
    W, H = int(size[0]), int(size[1])
    if W < _SHEET_MIN[0] or H < _SHEET_MIN[1]:
        raise ValueError(f"sheet size must be at least {_SHEET_MIN[0]}x{_SHEET_MIN[1]}, "
                         f"got {W}x{H}")
    path = _writable(path)
    picks = key_frames(qa) if frames is None else _frames_from_times(qa, frames)
    n = len(picks)
    sec = seconds(qa)

    # ---- layout in pixels (x from the left, y from the top)
    pad, title_h, label_w, cb_w, header_h, gap, gap3 = 14, 66, 34, 104, 44, 8, 58
    grid_w = W - 2 * pad - label_w - cb_w
    ph = int((H - title_h - header_h - gap - gap3 - pad) / 2.8)
    r3h = H - title_h - header_h - gap - gap3 - pad - 2 * ph
    pw = int((grid_w - gap * (n - 1)) / n)
    x0 = pad + label_w
    y_rows = [title_h + header_h, title_h + header_h + ph + gap]
    y3 = y_rows[1] + ph + gap3

    lo, hi = motion_box(qa)
    cam = _Camera(qa, lo, hi)
    deep_f = int(np.argmax(qa.pen_before))
    has_lattice = np.asarray(qa.lattice_rest).size > 0 and np.prod(qa.lattice_shape) > 0
    sl = (LatticeSlice(qa, (cam.right, cam.up, cam.fwd), deepest_contact(qa))
          if has_lattice else None)
    disp_max = _scale_max(sl.max_disp if sl is not None else 0.0)
    lat_cam = cam
    if sl is not None:      # framing the lattice and the motion
        lat_cam = _Camera(qa, np.minimum(lo, sl.box[0]), np.maximum(hi, sl.box[1]), sl.basis)
    # the lattice panel takes the width its picture needs (38..62 %), the plot the rest
    lat_w = int(np.clip(r3h * lat_cam.half_w / lat_cam.half_h, 0.38 * grid_w, 0.62 * grid_w))
    plot_w = grid_w - lat_w - 2 * gap
    lat_x = x0 + plot_w + 2 * gap

    # ---- 3D panels
    pv = _pyvista()
    ground = _ground(pv, qa, lo, hi, cam)
    images = {}

    p = _plotter(pv, (pw, ph))
    try:
        body = _Body(pv, qa)
        body_acts = body.add_to(p) + _add_ground(p, ground)
        p.enable_anti_aliasing("msaa", multi_samples=8)
        for col, (f, _) in enumerate(picks):
            for row, pos in enumerate((qa.source, qa.result)):
                body.set_frame(np.asarray(pos[f], float), f)
                cam.apply(p, pw / ph)
                p.render()
                images[row, col] = p.screenshot(return_img=True)
        if sl is not None:
            for a in body_acts:
                p.remove_actor(a, render=False)
            p.window_size = [lat_w, r3h]
            obst = _Body(pv, qa, with_body=False)
            obst.set_frame(np.asarray(qa.source[deep_f], float), deep_f)
            obst.add_to(p)
            _lattice_actors(pv, p, qa, sl, disp_max)
            par = np.asarray(qa.parents, dtype=np.int64)
            kids = np.flatnonzero(par >= 0)
            if len(kids):
                pos = np.asarray(qa.source[deep_f], float)
                p.add_mesh(_segments(pv, pos[par[kids]], pos[kids]), color=LINK_COLOR,
                           line_width=2, lighting=False, reset_camera=False)
            lat_cam.apply(p, lat_w / r3h)
            p.render()
            images["lattice"] = p.screenshot(return_img=True)
    finally:
        p.close()

    # ---- composition (matplotlib, Agg, fixed style)
    import matplotlib
    import matplotlib.style
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from .plot import draw_penetration

    def box(x, y, w, h):
        return [x / W, 1.0 - (y + h) / H, w / W, h / H]

    with matplotlib.style.context("default"), matplotlib.rc_context({"font.family": "DejaVu Sans"}):
        fig = Figure(figsize=(W / 100.0, H / 100.0), dpi=100, facecolor="white")
        title = qa.title or "usdlattice QA"
        fig.text(pad / W, 1 - 12 / H, title, ha="left", va="top",
                 fontsize=_fit(19, title, W - 2 * pad, 0.62), weight="bold")
        S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
        sub = (f"{len(qa.times)} frames, t = {float(qa.times[0]):g} to {float(qa.times[-1]):g} "
               f"at {float(qa.tcps):g} time codes/s  ·  body radius {_fmt_cm(qa.body_radius)}  ·  "
               f"{S} sphere{'s' if S != 1 else ''}  ·  deepest penetration "
               f"{_fmt_cm(np.max(qa.pen_before))} in the source, "
               f"{_fmt_cm(np.max(qa.pen_after))} in the result")
        fig.text(pad / W, 1 - 44 / H, sub, ha="left", va="top",
                 fontsize=_fit(12, sub, W - 2 * pad), color="#333333")
        for row, name in enumerate(("source", "result")):
            fig.text((pad + label_w / 2) / W, 1 - (y_rows[row] + ph / 2) / H, name,
                     rotation=90, ha="center", va="center", fontsize=16, weight="bold")
        for col, (f, lab) in enumerate(picks):
            x = x0 + col * (pw + gap)
            head = f"{col + 1}   {lab}" if lab else f"{col + 1}"
            fig.text((x + pw / 2) / W, 1 - (title_h + 8) / H, head, ha="center", va="top",
                     fontsize=_fit(13, head, pw, 0.62), weight="bold")
            cap = _frame_caption(qa, f, sec)
            fig.text((x + pw / 2) / W, 1 - (title_h + 27) / H, cap, ha="center", va="top",
                     fontsize=_fit(11.5, cap, pw), color="#333333")
            for row, pen in enumerate((qa.pen_before, qa.pen_after)):
                ax = fig.add_axes(box(x, y_rows[row], pw, ph))
                ax.imshow(images[row, col], interpolation="none", aspect="auto")
                ax.set_xticks([])
                ax.set_yticks([])
                for s in ax.spines.values():
                    s.set_color("#b0b0b0")
                _label_spheres(ax, qa, f, cam, pw, ph)
                bad = pen[f] > PEN_FRAME_EPS
                txt = f"penetration {_fmt_cm(pen[f])}"
                ax.text(0.03, 0.96, txt, transform=ax.transAxes,
                        ha="left", va="top", fontsize=_fit(12.5, txt, 0.9 * pw, 0.64),
                        weight="bold",
                        color="#c92a2a" if bad else "#2b8a3e",
                        bbox=dict(facecolor="white", edgecolor="none", alpha=0.85, pad=2.5))
        # penetration over time (legend above the axes, key frames numbered as the columns)
        head3 = y3 - gap3 + 4
        ax = fig.add_axes(box(x0 + 58, y3, plot_w - 58, r3h - 34))
        draw_penetration(ax, qa, marks=[f for f, _ in picks], legend_fontsize=10, compact=True)
        fig.text((x0 + plot_w / 2) / W, 1 - head3 / H, "penetration depth over time",
                 ha="center", va="top", fontsize=13, weight="bold")
        # lattice
        axl = fig.add_axes(box(lat_x, y3, lat_w, r3h))
        axl.set_xticks([])
        axl.set_yticks([])
        for s in axl.spines.values():
            s.set_color("#b0b0b0")
        if sl is not None:
            from matplotlib.lines import Line2D

            axl.imshow(images["lattice"], interpolation="none", aspect="auto")
            _label_spheres(axl, qa, deep_f, lat_cam, lat_w, r3h)
            axname = "XYZ"[sl.axis]
            lat_title = (f"lattice {sl.shape[0]}×{sl.shape[1]}×{sl.shape[2]}, {sl.view} view "
                         f"of layer {sl.index + 1}/{sl.shape[sl.axis]} "
                         f"({axname} = {sl.coord:.2f} m)")
            n_pin = int(_in_layer(sl, np.asarray(qa.pinned, float).reshape(-1, 3)).sum())
            key = [Line2D([], [], color=REST_COLOR, lw=1.5, label="rest"),
                   Line2D([], [], color=displacement_cmap()(0.8), lw=2.5,
                          label=f"deformed (max {_fmt_cm(sl.max_disp)})"),
                   Line2D([], [], color=CONSTRAINT_COLOR, lw=2.5, label="constraint"),
                   Line2D([], [], color=PINNED_COLOR, marker="o", ms=4, lw=0,
                          label=f"pinned ({n_pin} in layer)")]
            axl.legend(handles=key, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=4,
                       frameon=False, fontsize=10, handlelength=1.5, columnspacing=1.0,
                       borderaxespad=0.1, handletextpad=0.4)
            axl.text(0.01, 0.02, f"skeleton, obstacles: frame {deep_f}",
                     transform=axl.transAxes, ha="left", va="bottom", fontsize=9.5,
                     color="#444444")
        else:
            lat_title = "lattice"
            axl.text(0.5, 0.5, "no lattice in this QA data", transform=axl.transAxes,
                     ha="center", va="center", fontsize=13, color="#666666")
        fig.text((lat_x + lat_w / 2) / W, 1 - head3 / H, lat_title, ha="center", va="top",
                 fontsize=13, weight="bold")
        # colour bars
        cbx = W - pad - cb_w + 22
        cax = fig.add_axes(box(cbx, y_rows[0] + 10, 20, 2 * ph + gap - 20))
        cb = fig.colorbar(ScalarMappable(Normalize(0, DEPTH_MAX * 100), depth_cmap()), cax=cax)
        cb.set_label("body penetration depth (cm)", fontsize=12)
        cb.ax.tick_params(labelsize=10.5)
        cb.set_ticks(np.arange(0, DEPTH_MAX * 100 + 1e-9, 1))
        cb.set_ticklabels([f"{v:g}" for v in np.arange(0, DEPTH_MAX * 100 + 1e-9, 1)][:-1]
                          + [f"≥{DEPTH_MAX * 100:g}"])
        cax2 = fig.add_axes(box(cbx, y3 + 6, 20, r3h - 12))
        cb2 = fig.colorbar(ScalarMappable(Normalize(0, disp_max * 100), displacement_cmap()),
                           cax=cax2)
        cb2.set_label("lattice displacement (cm)", fontsize=12)
        cb2.ax.tick_params(labelsize=10.5)
        try:
            fig.savefig(path, dpi=100, metadata={"Software": None})
        except OSError as e:
            raise OutputError(f"cannot write {path}: {e}") from e
    return [float(qa.times[f]) for f, _ in picks]


# --------------------------------------------------------------------------- movie
def _fonts(size):
    """DejaVu Sans regular and bold at ``size`` px, from matplotlib's own font files."""
    import matplotlib
    from PIL import ImageFont

    d = Path(matplotlib.get_data_path()) / "fonts" / "ttf"
    return {"regular": ImageFont.truetype(str(d / "DejaVuSans.ttf"), size),
            "bold": ImageFont.truetype(str(d / "DejaVuSans-Bold.ttf"), size)}


def movie(qa, path, fps=None, size=None) -> int:
    """Write a before/after animation, source left and result right.

    Frames are subsampled evenly to at most :data:`MOVIE_MAX_FRAMES`. ``.gif`` is
    always available (Pillow); ``.mp4`` needs the ``imageio-ffmpeg`` package.

    Parameters
    ----------
    qa : QAData
    path : str or Path
        ``.gif`` or ``.mp4``.
    fps : float, optional
        Frames per second; default real time for the kept frames, at least 8 and at
        most 30.
    size : (2,) int, optional
        Width and height in pixels; default 1280 x 720 (mp4) or 960 x 540 (gif).

    Returns
    -------
    n : int
        Number of frames written.
    """
    _check_qa(qa)
    path = _writable(path)
    ext = path.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise OutputError(f"cannot write a movie as {path.name}: use .gif or .mp4")
    if ext == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as e:
            raise OutputError("writing .mp4 needs the imageio-ffmpeg package "
                              "(pip install imageio-ffmpeg); .gif works without it") from e
    F = len(qa.times)
    step = max(1, math.ceil(F / MOVIE_MAX_FRAMES))
    idx = list(range(0, F, step))
    if fps is None:
        tcps = float(qa.tcps) if qa.tcps and qa.tcps > 0 else 24.0
        fps = min(30.0, max(8.0, tcps / step))
    if size is None:
        size = (1280, 720) if ext == ".mp4" else (960, 540)
    W, H = int(size[0]) // 16 * 16, int(size[1]) // 16 * 16
    sec = seconds(qa)

    head = max(28, H // 14)
    gap = max(4, W // 200)
    pw, ph = (W - gap) // 2, H - head
    pv = _pyvista()
    lo, hi = motion_box(qa)
    cam = _Camera(qa, lo, hi)
    ground = _ground(pv, qa, lo, hi, cam)
    p = _plotter(pv, (pw, ph))
    panels = []
    try:
        body = _Body(pv, qa)
        body.add_to(p)
        _add_ground(p, ground)
        p.enable_anti_aliasing("msaa", multi_samples=4)
        for f in idx:
            pair = []
            for pos in (qa.source, qa.result):
                body.set_frame(np.asarray(pos[f], float), f)
                cam.apply(p, pw / ph)
                p.render()
                pair.append(p.screenshot(return_img=True))
            panels.append(pair)
    finally:
        p.close()

    from PIL import Image, ImageDraw

    fonts = _fonts(max(12, H // 34))
    frames = []
    for f, (a, b) in zip(idx, panels):
        im = Image.new("RGB", (W, H), "white")
        im.paste(Image.fromarray(a[..., :3]), (0, head))
        im.paste(Image.fromarray(b[..., :3]), (pw + gap, head))
        d = ImageDraw.Draw(im)
        d.text((gap, head // 2), qa.title or "usdlattice QA", font=fonts["bold"], fill="black",
               anchor="lm")
        d.text((W - gap, head // 2), _frame_caption(qa, f, sec), font=fonts["regular"],
               fill="#333333", anchor="rm")
        for col, (name, pen) in enumerate((("source", qa.pen_before), ("result", qa.pen_after))):
            x = col * (pw + gap) + gap * 2
            d.text((x, head + gap * 2), name, font=fonts["bold"], fill="black")
            bad = pen[f] > PEN_FRAME_EPS
            d.text((x, head + ph - gap * 2), f"penetration {_fmt_cm(pen[f])}",
                   font=fonts["bold"], fill="#c92a2a" if bad else "#2b8a3e", anchor="ld")
        frames.append(np.asarray(im))

    import imageio.v2 as imageio
    try:
        if ext == ".gif":
            imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
        else:
            with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", quality=7,
                                    macro_block_size=16) as w:
                for fr in frames:
                    w.append_data(fr)
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e}") from e
    return len(frames)
