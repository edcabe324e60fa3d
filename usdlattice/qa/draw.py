"""Drawing primitives of the QA pictures (PyVista): capsule bodies, ground, lattice layer.

PyVista is imported lazily (:func:`load_pyvista`), never at module import.
"""
from __future__ import annotations

import ctypes.util
import math
import os

import numpy as np

from usdlattice.errors import OutputError

from .layout import bone_penetration
from .style import (BACKGROUND, CONSTRAINT_COLOR, DEPTH_MAX, GROUND_COLOR, GROUND_LINE_COLOR, LINK_COLOR,
                    PINNED_COLOR, REST_COLOR, SPHERE_COLOR, SPHERE_OPACITY, depth_cmap, displacement_cmap,
                    to_rgb)

def capsule_template(n_theta=24, n_lat=7):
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


def frames_along(d):
    """Orthonormal (u, v) completing unit directions ``d`` ``(n,3)``."""
    a = np.zeros_like(d)
    a[np.arange(len(d)), np.argmin(np.abs(d), axis=1)] = 1.0
    u = np.cross(d, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(d, u)


def faces_vtk(tri, n_copies, n_pts):
    off = (np.arange(n_copies) * n_pts)[:, None, None]
    f = (tri[None] + off).reshape(-1, 3)
    return np.hstack([np.full((len(f), 1), 3), f]).ravel()


def vertex_normals(X, tri):
    """Area-weighted vertex normals of a triangle mesh, ``(V,3)`` unit (0 off the mesh).

    Parameters
    ----------
    X : (V,3) float
    tri : (T,3) int
    """
    n = np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]])  # (T,3)
    N = np.zeros_like(X)
    for k in range(3):
        np.add.at(N, tri[:, k], n)
    L = np.linalg.norm(N, axis=1, keepdims=True)
    return N / np.where(L > 0, L, 1.0)


def vertex_depth(X, centers, radii):
    """Depth of each point inside the spheres (the deepest), ``(V,) float`` meters.

    Parameters
    ----------
    X : (V,3) float
    centers : (S,3) float
    radii : (S,) float
        0 for an absent sphere.
    """
    if len(radii) == 0:
        return np.zeros(len(X))
    d = np.linalg.norm(X[:, None, :] - centers[None], axis=-1)                # (V,S)
    dv = np.where(radii[None] > 0, radii[None] - d, 0.0)
    return np.maximum(dv.max(axis=1), 0.0)


class BodyActors:
    """The body (the skinned mesh where ``qa`` has one, capsules otherwise), parent
    links and obstacle spheres, updated per frame."""

    def __init__(self, pv, qa, with_body=True):
        self.qa = qa
        self.bones = np.asarray(qa.bones, dtype=np.int64).reshape(-1, 2)
        self.skin = None
        if with_body and qa.has_skin:
            self.skin = qa.skin
            tri = np.asarray(qa.skin.faces, dtype=np.int64).reshape(-1, 3)
            self.mesh = pv.PolyData(np.zeros((qa.skin.n_points, 3)),
                                    np.hstack([np.full((len(tri), 1), 3), tri]).ravel())
            self.mesh.point_data["rgb"] = np.zeros((qa.skin.n_points, 3), np.uint8)
            self.tri = tri
        if not with_body or self.skin is not None:
            self.bones = self.bones[:0]
        P0, top, tri = capsule_template()
        self.P0, self.top = P0, top
        nb = max(1, len(self.bones))
        self.caps = pv.PolyData(np.zeros((nb * len(P0), 3)), faces_vtk(tri, nb, len(P0)))
        self.caps.point_data["rgb"] = np.zeros((nb * len(P0), 3), np.uint8)
        S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
        self.S = S
        ns = max(1, S)
        self.spheres = pv.PolyData(np.zeros((ns * len(P0), 3)), faces_vtk(tri, ns, len(P0)))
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

    def set_frame(self, pos, f, world=None):
        """Place the body and the obstacles of frame ``f``.

        Parameters
        ----------
        pos : (J,3) float
            Joint positions.
        f : int
        world : (J,4,4) float, optional
            Joint world transforms, to skin the mesh (needed when it is drawn).
        """
        qa = self.qa
        if self.skin is not None:
            from usdlattice.solve.skin import skin_points

            X = skin_points(self.skin, np.asarray(world, float)[None])[0]
            self.mesh.points = X
            self.mesh.point_data["Normals"] = vertex_normals(X, self.tri)
            self.mesh.point_data.active_normals_name = "Normals"
            depth = vertex_depth(X, np.asarray(qa.centers[f], float).reshape(-1, 3),
                                 np.asarray(qa.radii[f], float).reshape(-1))
            self.mesh.point_data["rgb"] = to_rgb(self.cmap, depth, DEPTH_MAX)
            self.mesh.point_data.active_scalars_name = "rgb"
        r = float(qa.body_radius)
        P0, top = self.P0, self.top
        if len(self.bones):
            A = pos[self.bones[:, 0]]
            B = pos[self.bones[:, 1]]
            d = B - A
            L = np.linalg.norm(d, axis=1)
            d = np.where(L[:, None] > 1e-9, d / np.where(L > 1e-9, L, 1.0)[:, None],
                         np.array([0.0, 0.0, 1.0]))
            u, v = frames_along(d)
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
            rgb = to_rgb(self.cmap, depth, DEPTH_MAX)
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
        if self.skin is not None:
            acts.append(plotter.add_mesh(self.mesh, scalars="rgb", rgb=True, smooth_shading=True,
                                         ambient=0.25, diffuse=0.8, specular=0.15,
                                         show_scalar_bar=False, reset_camera=False))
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


def ground_plane(pv, qa, lo, hi, cam):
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
    return plane, segment_lines(pv, segs[:, 0], segs[:, 1]), step


def add_ground(plotter, ground):
    plane, lines, _ = ground
    a = plotter.add_mesh(plane, color=GROUND_COLOR, lighting=False, reset_camera=False)
    b = plotter.add_mesh(lines, color=GROUND_LINE_COLOR, line_width=1, lighting=False,
                         reset_camera=False)
    return [a, b]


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


def grid_mesh(pv, P):
    """StructuredGrid from a 2D array of points ``(a,b,3)``."""
    P3 = P[:, :, None, :]
    return pv.StructuredGrid(P3[..., 0], P3[..., 1], P3[..., 2])


def segment_lines(pv, A, B):
    n = len(A)
    pts = np.stack([A, B], axis=1).reshape(-1, 3)
    return pv.PolyData(pts, lines=np.hstack([np.full((n, 1), 2),
                                             np.arange(2 * n).reshape(n, 2)]).ravel())


def in_layer(sl, P):
    """Mask of points ``(n,3)`` lying in the slice's layer (within half a cell)."""
    return np.abs(P[:, sl.axis] - sl.coord) <= 0.5 * max(sl.h, 1e-6) + 1e-9


def lattice_actors(pv, plotter, qa, sl, vmax):
    acts = []
    rest = grid_mesh(pv, sl.rest)
    acts.append(plotter.add_mesh(rest, style="wireframe", color=REST_COLOR, line_width=1,
                                 lighting=False, reset_camera=False))
    deformed = grid_mesh(pv, sl.deformed)
    deformed.point_data["rgb"] = to_rgb(displacement_cmap(), sl.disp.ravel(order="F"), vmax)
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
        acts.append(plotter.add_mesh(segment_lines(pv, cr, ct), color=CONSTRAINT_COLOR, line_width=3,
                                     lighting=False, reset_camera=False))
        acts.append(plotter.add_mesh(pv.PolyData(ct), color=CONSTRAINT_COLOR, point_size=6,
                                     render_points_as_spheres=True, reset_camera=False))
    pin = np.asarray(qa.pinned, float).reshape(-1, 3)
    if len(pin):
        show = pin[in_layer(sl, pin)]
        if len(show):
            acts.append(plotter.add_mesh(pv.PolyData(show), color=PINNED_COLOR, point_size=5,
                                         render_points_as_spheres=True, reset_camera=False))
    return acts


def load_pyvista():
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


def new_plotter(pv, size, shape=(1, 1)):
    p = pv.Plotter(off_screen=True, window_size=list(size), shape=shape, border=False,
                   lighting="light_kit", theme=pv.themes.DocumentTheme())
    p.set_background(BACKGROUND)
    return p
