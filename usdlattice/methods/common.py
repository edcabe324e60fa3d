"""What both methods share: settings, the result types, the paper's lattice and pins.

NumPy and the solvers only; no USD.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from usdlattice import constants as K
from usdlattice.solve.body import body_points
from usdlattice.solve.constraints import Targets
from usdlattice.solve.lattice import Lattice, build
from usdlattice.types import Motion, Obstacles


@dataclass
class Settings:
    """Effective settings for one skeleton (meters)."""

    cell_size: float = K.CELL_SIZE
    body_radius: float = K.BODY_RADIUS
    margin: float = K.MARGIN
    method: str = "default"
    max_iterations: int = K.MAX_ITERATIONS
    rom_margin: float = K.ROM_MARGIN_DEG  # degrees beyond the clip's own range of motion
    solver: str = "ours"
    max_vertices: int = K.MAX_VERTICES
    jobs: int = 0  # worker processes for the time windows; 0: one per available core
    ground: float | None = None
    ground_heights: object = None  # callable (x, z) -> height, for --ground meshes
    skin: object = None  # usdlattice.types.Skin: the bound meshes are the body (default method)
    default_scale: float = 1.0  # factor on the default lengths for the character's size


@dataclass
class LatticeSolve:
    """One solved lattice: rest grid, deformed vertices, constraints, frames it drives."""

    lattice: Lattice
    U: np.ndarray
    targets: Targets
    pinned: np.ndarray
    frames: np.ndarray  # (F,) float weight in [0, 1] of this lattice per frame


@dataclass
class Deformation:
    """Result of deforming one skeleton's motion."""

    world: np.ndarray
    Q: np.ndarray
    bones: np.ndarray
    nonrigid: list
    chained: np.ndarray
    in_body: np.ndarray
    solves: list
    pen_before: np.ndarray
    pen_after: np.ndarray
    ground: float
    iterations: int = 1
    notes: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    #: Wall time of this run (s), all its stages (its ``timings`` overlap: the skin's
    #: measures run inside the constraints').
    run_s: float = 0.0
    #: Deepest clearance deficit (m, body radius + margin) before each iteration.
    residuals: list = field(default_factory=list)
    #: ARAP factorisations computed and ARAP solves run.
    factorisations: int = 1
    arap_solves: int = 1
    #: Processes that solved the lattices (see usdlattice.methods.workers).
    jobs: int = 1
    #: The skin fitted to the bones (usdlattice.solve.skin.SkinBody) when it was the body.
    body: object = None
    #: Per time window of the default method: iterations that gave it new targets.
    window_iterations: list = field(default_factory=list)
    #: Fixed-set changes served by a low-rank update of a cached factor (solve/lowrank.py).
    low_rank_updates: int = 0
    #: What the last stage took back toward the source to keep the motion plausible
    #: (usdlattice.solve.guard): frames, per-defect frame counts, joints, what is left.
    guard: dict = field(default_factory=dict)
    #: Whether the whole stance could move (usdlattice.solve.stance) and by what offset.
    stance: dict = field(default_factory=dict)
    #: Whether a path detour (usdlattice.solve.path) was there to take, and its size.
    detour: dict = field(default_factory=dict)
    #: Where the hips were held within reach of planted feet (usdlattice.solve.ik.hip_hold):
    #: frames and the largest hold (m).
    hold: dict = field(default_factory=dict)
    #: The edits the default method tried after deforming as it stands (a moved stance, a
    #: step aside, a path detour, the hips freed): ``{"kept": run, "faults": {run: n}}``,
    #: each run's count of issue 14's bounds missed (``plausibility_faults``); empty
    #: where none was tried.
    edits: dict = field(default_factory=dict)
    #: How far the result leaves the clip's own widened range of motion: ``deg``, the
    #: largest excess of a limited joint (degrees), and ``hip``, whether that joint is a
    #: leg's hip (the default method's measure; empty where it does not limit).
    rom: dict = field(default_factory=dict)
    #: Whether an obstacle moves faster than ``constants.SWEEP_SPEED`` (scaled): one the
    #: default method may push the body out of across its motion (``SWEEP_PUSH``).
    sweeps: bool = False


def animated_mask(motion: Motion, anim_to_skel: np.ndarray | None) -> np.ndarray:
    J = motion.n_joints
    if anim_to_skel is None:
        return np.ones(J, bool)
    m = np.zeros(J, bool)
    m[anim_to_skel[anim_to_skel >= 0]] = True
    return m


def ground_height(P, in_body, up, settings: Settings) -> float:
    """Height of the lattice's bottom layer: the lowest body joint, or the lowest point of
    the ``--ground`` mesh under the body."""
    if settings.ground is not None:
        return float(settings.ground)
    sel = body_points(P, in_body)
    if settings.ground_heights is not None:
        pts = sel.reshape(-1, 3)
        return float(min(settings.ground_heights.height(pts).min(), pts[:, up].min()))
    return float(sel[..., up].min())


def body_lattice(P, in_body, up, ground, settings: Settings) -> Lattice:
    """The paper's lattice: the box of every frame's body joints, padded by the body
    radius, its bottom layer on the ground."""
    pts = body_points(P, in_body).reshape(-1, 3)
    return build(pts.min(0), pts.max(0), settings.cell_size, up, ground,
                 pad=settings.body_radius, max_vertices=settings.max_vertices)


def pinned_vertices(lat: Lattice, settings: Settings) -> np.ndarray:
    """Lattice vertices glued to the ground: the bottom layer, or with a ``--ground`` mesh
    every vertex at or below it, ``(k,) int``."""
    if settings.ground_heights is None:
        return lat.bottom()
    V = lat.vertices()
    h = settings.ground_heights.height(V)
    return np.union1d(lat.bottom(), np.flatnonzero(V[:, lat.up] <= h + 1e-9))


def sphere_like(obstacles: Obstacles):
    """Spheres plus capsule obstacles approximated by spheres along each capsule."""
    centers, radii = obstacles.centers, obstacles.radii
    if obstacles.n_capsules:
        ts = np.linspace(0.0, 1.0, 5)
        caps = obstacles.capsules
        cc = caps[:, :, None, 0, :] * (1 - ts)[None, None, :, None] + \
            caps[:, :, None, 1, :] * ts[None, None, :, None]
        F = caps.shape[0]
        cc = cc.reshape(F, -1, 3)
        rr = np.repeat(obstacles.capsule_radii, len(ts))[None, :].repeat(F, axis=0)
        centers = np.concatenate([centers, cc], axis=1)
        radii = np.concatenate([radii, rr], axis=1)
    return centers, radii
