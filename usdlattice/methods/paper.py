"""The paper's method: Oshita (MiG 2017), one faithful single pass.

One static lattice over the whole clip, the body's cells pulled to the sphere
surfaces along ``c - v`` (farthest wins), the bottom layer pinned, ARAP, joints
moved with their cells, rotations refit root to leaf.
"""
from __future__ import annotations

import time

import numpy as np

from usdlattice.solve.arap import precompute_lattice
from usdlattice.solve.body import body_points, frame_penetration, joint_classes, rigid_bones
from usdlattice.solve.constraints import paper_targets
from usdlattice.solve.lattice import deform_points
from usdlattice.solve.pose import refit
from usdlattice.types import Motion, Obstacles

from .common import (Deformation, LatticeSolve, Settings, animated_mask, body_lattice, ground_height,
                     pinned_vertices, sphere_like)


def deform_paper(motion: Motion, obstacles: Obstacles, settings: Settings,
                 anim_to_skel=None, progress=None) -> Deformation:
    """The paper's single pass.

    Parameters
    ----------
    motion : Motion
    obstacles : Obstacles
    settings : Settings
    anim_to_skel : (A,) int, optional
    progress : callable(stage: str, done: int, total: int), optional

    Returns
    -------
    Deformation
    """
    tm = {}
    t0 = time.perf_counter()
    P = motion.positions
    up = motion.up
    bones, nonrigid = rigid_bones(P, motion.parents, motion.world)
    chained, in_body = joint_classes(P, motion.parents, motion.world)
    ground = ground_height(P, in_body, up, settings)
    pen_before = frame_penetration(P, bones, obstacles, settings.body_radius)
    body_P = body_points(P, in_body)
    lat = body_lattice(P, in_body, up, ground, settings)
    tm["lattice"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    centers, radii = sphere_like(obstacles)
    center = body_P.reshape(-1, 3).mean(axis=0)
    cb = None if progress is None else (lambda d: progress("constraints", d, motion.n_frames))
    targets = paper_targets(lat, P, bones, centers, radii, settings.body_radius, center, cb)
    tm["constraints"] = time.perf_counter() - t0

    V = lat.vertices()
    bottom = pinned_vertices(lat, settings)
    pinned = np.setdiff1d(bottom, targets.index)
    t0 = time.perf_counter()
    if targets.index.size == 0:
        U = V.copy()
    else:
        fixed = np.concatenate([targets.index, pinned])
        bc = np.concatenate([targets.position, V[pinned]])
        solver = precompute_lattice(lat, fixed, solver=settings.solver)
        U = solver.solve(bc)
    tm["arap"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    Q = P.copy()
    if targets.index.size:
        Q[:, in_body] = deform_points(lat, U, P[:, in_body])
    world = refit(motion.world, Q, motion.parents, chained, animated_mask(motion, anim_to_skel)) \
        if targets.index.size else motion.world.copy()
    tm["pose"] = time.perf_counter() - t0
    pen_after = frame_penetration(world[:, :, 3, :3], bones, obstacles, settings.body_radius)
    solve = LatticeSolve(lattice=lat, U=U, targets=targets, pinned=pinned,
                         frames=np.ones(motion.n_frames))
    return Deformation(world=world, Q=Q, bones=bones, nonrigid=nonrigid, chained=chained,
                       in_body=in_body, solves=[solve], pen_before=pen_before,
                       pen_after=pen_after, ground=ground, timings=tm)
