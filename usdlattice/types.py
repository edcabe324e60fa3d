"""Small dataclasses passed between pipeline stages (NumPy only, no ``pxr``).

Everything is in meters, in the stage's own axes (the up axis is ``up``:
1 for Y-up, 2 for Z-up). Matrices are USD's row-vector convention
(``p' = p @ M``; translation in ``M[3, :3]``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Motion:
    """One skeleton's baked motion.

    Attributes
    ----------
    skeleton, animation : str
        Composed prim paths of the Skeleton and its bound SkelAnimation.
    times : (F,) float
        Stage time codes of the animation's samples.
    joints : list of str
        Joint tokens in Skeleton order.
    parents : (J,) int
        Parent index per joint (-1 for a root).
    world : (F,J,4,4) float
        Joint world transforms in meters.
    skel_world : (F,4,4) float
        The Skeleton prim's local-to-world transform in meters.
    up : int
        Up axis index.
    tcps : float
        The stage's timeCodesPerSecond (``times / tcps`` are seconds).
    """

    skeleton: str
    animation: str
    times: np.ndarray
    joints: list
    parents: np.ndarray
    world: np.ndarray
    skel_world: np.ndarray
    up: int = 1
    tcps: float = 24.0

    @property
    def positions(self) -> np.ndarray:
        """Joint world positions, ``(F,J,3) float``."""
        return self.world[:, :, 3, :3]

    @property
    def n_frames(self) -> int:
        return int(self.world.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.world.shape[1])


@dataclass
class Obstacles:
    """Sphere (and capsule) obstacles sampled at the motion's times.

    Attributes
    ----------
    names : list of str
        Prim path per sphere.
    centers : (F,S,3) float
        World centres, meters.
    radii : (F,S) float
        World radii, meters; 0 where the sphere is invisible at that time.
    capsules : (F,C,2,3) float
        Segment end points of capsule obstacles (other characters' bones), meters.
    capsule_radii : (C,) float
    capsule_names : list of str
    """

    names: list
    centers: np.ndarray
    radii: np.ndarray
    capsules: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2, 3)))
    capsule_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    capsule_names: list = field(default_factory=list)

    @property
    def n_spheres(self) -> int:
        return int(self.radii.shape[1]) if self.radii.ndim == 2 else 0

    @property
    def n_capsules(self) -> int:
        return int(self.capsule_radii.shape[0])


@dataclass
class QAData:
    """Everything a QA render or plot needs for one skeleton (meters).

    Attributes
    ----------
    times : (F,) float
        Stage time codes.
    tcps : float
        timeCodesPerSecond, for captions in seconds.
    up : int
        Up axis index.
    parents : (J,) int
    bones : (B,2) int
        Joint index pairs (parent, child) of the body capsules.
    body_radius : float
    source : (F,J,3) float
        Source joint positions.
    result : (F,J,3) float
        Deformed joint positions.
    centers : (F,S,3) float
    radii : (F,S) float
    pen_before, pen_after : (F,) float
        Deepest penetration per frame (meters).
    ground : float
        Ground height along ``up``.
    lattice_shape : (3,) int
        Vertex counts.
    lattice_rest, lattice_deformed : (n,3) float
    constraint_rest, constraint_target : (k,3) float
        Constraint segments (rest vertex -> target).
    pinned : (m,3) float
    title : str
    skin : Skin, optional
        The bound meshes; when given (with ``source_world`` and ``result_world``) the
        body panels draw the skinned mesh instead of capsules.
    source_world, result_world : (F,J,4,4) float, optional
        Joint world transforms of the source and the result (meters), to skin the
        shown frames (:func:`usdlattice.solve.skin.skin_points`).
    defects : dict, optional
        Frame indices of the result's plausibility defects, ``{"hinge": [...], "twist":
        [...], "pop": [...]}`` (the report's ``metrics.plausibility.frames``): marked on
        the penetration plot.
    groups : (S,) int, optional
        The obstacle each sphere belongs to (0, 1, ... in order of first appearance): a
        box, capsule or cylinder is read as many spheres (usd/cover.py), shown and
        labelled as one obstacle. None: each sphere is its own.
    """

    times: np.ndarray
    tcps: float
    up: int
    parents: np.ndarray
    bones: np.ndarray
    body_radius: float
    source: np.ndarray
    result: np.ndarray
    centers: np.ndarray
    radii: np.ndarray
    pen_before: np.ndarray
    pen_after: np.ndarray
    ground: float
    lattice_shape: tuple
    lattice_rest: np.ndarray
    lattice_deformed: np.ndarray
    constraint_rest: np.ndarray
    constraint_target: np.ndarray
    pinned: np.ndarray
    title: str = ""
    skin: "Skin | None" = None
    source_world: np.ndarray | None = None
    result_world: np.ndarray | None = None
    defects: dict | None = None
    groups: np.ndarray | None = None

    @staticmethod
    def groups_of(names) -> np.ndarray:
        """``(S,) int``: each sphere's obstacle by its prim path, numbered in order of first
        appearance (a box's covering spheres share its path)."""
        first = {}
        return np.array([first.setdefault(n, len(first)) for n in names], int)

    def obstacle_groups(self) -> np.ndarray:
        """:attr:`groups`, or one obstacle per sphere, ``(S,) int``."""
        S = self.radii.shape[1] if np.ndim(self.radii) == 2 else 0
        if self.groups is None or len(self.groups) != S:
            return np.arange(S)
        return np.asarray(self.groups, int)

    @property
    def has_skin(self) -> bool:
        """True when the body panels draw the skinned mesh."""
        return (self.skin is not None and self.source_world is not None
                and self.result_world is not None and len(self.skin.faces) > 0)


@dataclass
class Skin:
    """The meshes bound to one Skeleton, ready for linear blend skinning (meters).

    A point's world position at a frame is
    ``sum_i weights[v, i] * ([points[v], 1] @ inv_bind[joints[v, i]] @ world[joints[v, i]])``
    with ``world`` the joint world transforms of :class:`Motion` (UsdSkel's LBS in
    skeleton space, then the Skeleton's local-to-world).

    Attributes
    ----------
    points : (V,3) float
        Rest points with the ``geomBindTransform`` applied (skeleton space, meters).
    joints : (V,k) int
        Influencing joints, in the Skeleton's joint order.
    weights : (V,k) float
        Normalised weights (0 for unused slots).
    inv_bind : (J,4,4) float
        Inverse bind transforms (translation in meters).
    meshes : list of str
        Prim path of each mesh, in the order of ``points``.
    counts : (M,) int
        Points per mesh.
    methods : list of str
        UsdSkel skinning method per mesh (``classicLinear``; others are skinned as LBS).
    faces : (T,3) int
        Triangles of the meshes (their faces fanned), indexing ``points``; only for
        drawing (points of prims without faces are in no triangle).
    unmodeled : list of (str, str, float)
        What the skin leaves out that moves its points as UsdSkel draws them: (mesh,
        ``"blend shapes"`` or ``"animated points"``, the largest move of a point, m).
    """

    points: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    inv_bind: np.ndarray
    meshes: list
    counts: np.ndarray
    methods: list
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    unmodeled: list = field(default_factory=list)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])
