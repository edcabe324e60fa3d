"""Tolerances and defaults, in one place (meters unless stated)."""

#: Default lattice cell edge (m), from the paper.
CELL_SIZE = 0.1
#: Default capsule radius around rigid bones (m).
BODY_RADIUS = 0.08
#: Default clearance margin added beyond sphere radius + body radius (m).
MARGIN = 0.01
#: Default avoidance iterations for the default method.
MAX_ITERATIONS = 16
#: ARAP local/global iterations per solve.
ARAP_ITERATIONS = 10
#: Default maximum lattice vertex count (about 1 GB of solver memory).
MAX_VERTICES = 400_000

#: A bone is rigid when (max - min) length over the clip is below this fraction of its mean length...
RIGID_REL_TOL = 1e-3
#: ...or below this absolute length (m).
RIGID_ABS_TOL = 1e-4
#: Bones shorter than this (m) are zero-length: no capsule, no aim constraint.
ZERO_BONE = 1e-4
#: Penetration below this depth (m) counts as none when counting penetrating frames.
PEN_FRAME_EPS = 0.005
#: Bodies farther than this (m) from every obstacle are "idle" for the idle-displacement metric.
IDLE_DISTANCE = 0.25
#: Displacements below this (m) are treated as no deformation (source values are kept verbatim).
UNTOUCHED_EPS = 1e-7
#: Foot plant detection: height above ground, as a fraction of body height.
PLANT_HEIGHT_FRAC = 0.06
#: Foot plant detection: speed, in body heights per second.
PLANT_SPEED_FRAC = 0.35
#: Floor of the source's mean joint acceleration in the acceleration ratio (m/s^2).
ACCEL_FLOOR = 1.0

#: Fraction of a leg's length kept in reserve when a plant must move so that its
#: hip can reach it (a fully straight leg has no room for the IK).
LEG_RESERVE = 0.005
#: Plant offsets shorter than this (m) are dropped: the plant stays exactly.
PLANT_SHIFT_MIN = 1e-4
#: Alternating projections when a plant is moved to where its hip can reach it.
PLANT_PROJECTIONS = 64

#: Broad phase (solve/broadphase.py): frames per chunk of the body's swept bounds.
#: Only the speed of the cull depends on it, never which spheres matter.
BROADPHASE_CHUNK = 8
#: Broad phase: room for the deformation to bring the body nearer a sphere, as a
#: fraction of the body's height (added to body radius + margin + IDLE_DISTANCE).
BROADPHASE_MOTION_FRAC = 0.5
