"""Tolerances and defaults, in one place (meters unless stated).

Lengths of the method are given for a character of ``REFERENCE_HEIGHT``; a character
of another size uses them times its own height over it (:func:`usdlattice.solve.feet.length_scale`),
so a 12 cm toy and a giant are treated alike. Those are marked "(scaled)" below.
"""

#: Height (m) of the tallest joint above the ground over the clip at which the lengths
#: marked "(scaled)" are given (an adult's head joint; the shared clips measure 1.2-1.6 m).
REFERENCE_HEIGHT = 1.5

#: Default lattice cell edge (m), from the paper.
CELL_SIZE = 0.1
#: Default capsule radius around rigid bones (m).
BODY_RADIUS = 0.08
#: A character whose size (its body joints' largest extent at one frame) over
#: REFERENCE_HEIGHT is within this band keeps the default CELL_SIZE, BODY_RADIUS and
#: MARGIN; beyond the band's squares (under 0.375 m, over 6 m) they scale with its size,
#: and between they blend (solve/size.py). Lengths given or authored are never scaled.
DEFAULT_SIZE_BAND = (0.5, 2.0)
#: Default clearance margin added beyond sphere radius + body radius (m), with the default
#: body radius; with another ``--body-radius`` the default margin is ``MARGIN / BODY_RADIUS``
#: of it (an eighth).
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
#: A bone whose length varies more, by up to STRETCH_LEN_REL of its mean, but whose offset
#: keeps its direction in its parent's frame to STRETCH_DIR_DEG degrees, only stretches
#: (a squash-and-stretch rig, a capture with translation channels on every joint): it is
#: a body capsule of its length at each frame, and hangs from its parent with that
#: frame's offset. A joint whose offset turns in its parent's frame moves freely (a root
#: bone to hips that travel) and is left out of the body.
STRETCH_LEN_REL = 0.5
STRETCH_DIR_DEG = 1.0
#: Bones shorter than this (m) are zero-length: no capsule, no aim constraint.
ZERO_BONE = 1e-4
#: Capsule depths are computed pair by pair (frame, sphere) where no more than this share of
#: the pairs reaches the frame's body box (``body.near_pairs``), for all pairs above it.
CULL_DENSE = 0.5
#: Penetration below this depth (m, scaled) counts as none when counting penetrating frames.
PEN_FRAME_EPS = 0.005
#: Bodies farther than this (m, scaled) from every obstacle are "idle" for the idle-displacement
#: metric, and take no deformation in the default method.
IDLE_DISTANCE = 0.25
#: A sphere that holds the whole body on every frame and is this many times the body's
#: height or more is a dome or a set's enclosure, not an obstacle (solve/broadphase.py).
ENCLOSURE_HEIGHTS = 3.0
#: Displacements below this (m) are treated as no deformation (source values are kept verbatim).
UNTOUCHED_EPS = 1e-7
#: Foot plant detection: height above ground, as a fraction of body height.
PLANT_HEIGHT_FRAC = 0.06
#: A swing between two plants longer than this many fades of the change it carries
#: carries it over that many only, next to the plant moved farther (swing_offsets with a
#: pace; 0: across the whole swing).
LONG_SWING_RAMPS = 1.0
#: Foot plant detection: speed, in body heights per second.
PLANT_SPEED_FRAC = 0.35
#: Floor of the source's mean joint acceleration in the acceleration ratio (m/s^2, scaled).
ACCEL_FLOOR = 1.0

#: Fraction of a leg's length kept in reserve when a plant must move so that its
#: hip can reach it (a fully straight leg has no room for the IK).
LEG_RESERVE = 0.005
#: How much farther than the source a planted leg may be stretched at the same frame,
#: as a fraction of its length, before the hips are held back (ik.hip_hold).
HIP_SLACK = 0.02
#: How far the default method's last try lets the held hips down to reach a planted foot
#: (the knees bend), as a fraction of the leg's length (methods/default.py HOLD_DROP).
HOLD_DROP_FRAC = 0.04
#: Distance (m, scaled) from the hips beyond which the body takes none of their hold;
#: nearer joints take a share falling linearly to it.
HOLD_REACH = 0.6
#: Holds shorter than this (m, scaled) are not made: the slide they prevent is unseen,
#: and the refit they need would touch the pose for nothing.
HOLD_MIN = 0.001
#: Plant offsets shorter than this (m, scaled) are dropped: the plant stays exactly.
PLANT_SHIFT_MIN = 1e-4
#: Penetration below this (m, scaled) gets no new target in the default method.
TARGET_MIN_DEPTH = 1e-4
#: Alternating projections when a plant is moved to where its hip can reach it.
PLANT_PROJECTIONS = 64

#: A knee or elbow counts as bent beyond this (degrees); a reversal needs both the source's
#: and the result's bends beyond it.
HINGE_BEND_DEG = 15.0
#: A joint is a hinge by its motion when it bends beyond HINGE_BEND_DEG on at least this
#: fraction of the clip, always to one side of one plane of its parent's frame.
HINGE_MIN_FRACTION = 0.05
#: ...its bend normals stay within acos(HINGE_PLANE_COS) of their mean (one plane), and it
#: goes from nearly straight (at most HINGE_STRAIGHT_DEG) to flexed (HINGE_FLEX_DEG or more).
HINGE_PLANE_COS = 0.9
HINGE_STRAIGHT_DEG = 30.0
HINGE_FLEX_DEG = 45.0
#: A clamped hinge is kept this far (degrees) on its own side of its hinge plane.
HINGE_EPS_DEG = 1.0
#: Largest change (degrees) of a joint's twist about its own bone from the source's.
TWIST_LIMIT_DEG = 30.0
#: Default widening (degrees) of the clip's own range of motion (``--rom-margin``).
ROM_MARGIN_DEG = 30.0
#: A result whose joints leave that widened range by more than this (degrees) says so.
ROM_NOTE_DEG = 1.0
#: ... and one whose joint leaves it by more than this (degrees) keeps a broken pose: the
#: guard takes that joint back toward the source (solve/guard.py ROM_GUARD).
ROM_GUARD_DEG = 10.0
#: The default method enforces the limits smoothly in time: a clamp's correction is spread
#: (dilated, then low-passed) over this many seconds, and re-clamped LIMIT_PASSES times.
LIMIT_SMOOTH_S = 0.08
LIMIT_PASSES = 4
#: A fade of the default method adds at most these shares of the source's fastest joint
#: speed and largest joint acceleration (solve.timing.ramp_seconds): a larger detour
#: starts earlier and ends later, up to RAMP_MAX_S seconds.
RAMP_SPEED_FRAC = 0.25
RAMP_ACCEL_FRAC = 0.25
RAMP_MAX_S = 1.5
#: A brisk path detour (the default method's last try, methods/default.py
#: BRISK_DETOUR) fades as fast as the bounds allow: it adds at most what the fastest joint
#: and the largest acceleration may still gain (PEAK_SPEED_RATIO_MAX - 1 and
#: PEAK_ACCEL_RATIO_MAX - 1 of the source's), over at least BRISK_DETOUR_MIN_S.
BRISK_SPEED_FRAC = 0.5
BRISK_ACCEL_FRAC = 0.5
BRISK_DETOUR_MIN_S = 0.25
#: ... and the last try's, brisker still (methods/default.py BRISKER): the acceleration
#: a fade adds may reach this share of the source's largest. Beyond the share that keeps
#: every sum within PEAK_ACCEL_RATIO_MAX, the measured bounds decide.
BRISKER_ACCEL_FRAC = 0.75
#: A travelling character whose result's heading turns off the source's by more than this
#: (degrees; the report's heading change) is going sideways or backwards, not walking on:
#: the default method's capped try (methods/default.py TARGET_CAP) is not kept there.
HEADING_ROUND_DEG = 90.0
#: Limits are clamped this far (degrees) inside their bound (twist).
LIMIT_SLACK_DEG = 1.0
#: The leg IK turns a planted foot back to its source orientation, but its ankle's twist
#: about the foot bone changes by no more than this (degrees; see solve.ik._keep_foot_twist).
FOOT_TWIST_DEG = 15.0
#: Plausibility bounds of a result, as ratios to the source's own: largest one-frame joint
#: acceleration, fastest joint speed (the mean acceleration bound is ACCEL_RATIO_MAX).
PEAK_ACCEL_RATIO_MAX = 1.5
PEAK_SPEED_RATIO_MAX = 1.5
ACCEL_RATIO_MAX = 1.25
#: Largest drop of the hips below their source height (fraction of body height: 10 cm on a
#: 1.7 m body).
HIPS_DROP_FRAC = 0.06
#: The default method's pushes lower the hips by at most this fraction of the height
#: (the body above them bends instead; below HIPS_DROP_FRAC, which the result is judged by).
HIPS_CAP_FRAC = 0.05
#: Skinning works on chunks of frames whose blended matrices stay within this many bytes.
SKIN_CHUNK_BYTES = 64 * 2**20
#: Fitted capsule radius of a bone: this percentile of its skin points' distances to it.
SKIN_RADIUS_PERCENTILE = 98.0
#: A --body-radius or --margin over this many times the body's length is refused (a
#: capsule or a clearance ten times the character clears nothing it could mean).
SIZE_MAX_BODIES = 10.0
#: A --cell-size giving under this many cells along the body is refused (the lattice's
#: float arithmetic then fails; 1e-6: a cell a million times the body).
CELLS_MIN_REFUSE = 1e-6
#: Bone lengths changed by more than this (relative) are explained in a note (a rigid
#: rig keeps them to float precision, 1e-7).
BONE_CHANGE_NOTE = 1e-3
#: A skin point whose jointWeights sum farther than this from 1 is named (float weights
#: normalised by a DCC sum to 1 within 1e-6; half weights within 1e-3).
SKIN_WEIGHT_SUM_TOL = 2e-3
#: Source frames (evenly spaced) over which capsules are fitted to the skin.
SKIN_FIT_FRAMES = 64
#: The broad phase's capsule holds a bone's farthest skin point times this factor
#: (linear blend skinning moves points relative to their bone as joints bend).
SKIN_REACH_FACTOR = 1.25
#: Unit roundoff of USD's scalar types (relative precision of one authored value):
#: half 2^-11 (4.9e-4), float 2^-24 (6.0e-8), double 2^-53 (1.1e-16).
PRECISION = {"half": 2.0 ** -11, "float": 2.0 ** -24, "double": 2.0 ** -53}
#: The animation-values check (:func:`usdlattice.usd.precision.anim_mismatch`): a composed
#: entry may differ from UsdSkel's by this many ulps of the values it is made of (one
#: ulp is twice the unit roundoff), relative to their magnitude...
ANIM_VALUE_ULPS = 1.0
#: ...plus this many ulps of float arithmetic (UsdSkel composes in float: 9 and 12 ulps
#: measured on CesiumMan and RiggedFigure, whose quaternions are unit to 2-4 ulps).
ANIM_ARITHMETIC_ULPS = 64.0
#: A larger mismatch up to this relative size (quaternions stored with fewer digits
#: than their type holds, or renormalised in a coarser type) warns; beyond it the
#: values do not compose to UsdSkel's transforms and the animation is refused.
ANIM_WARN_REL = 1e-2
#: Broad phase (solve/broadphase.py): frames per chunk of the body's swept bounds.
#: Only the speed of the cull depends on it, never which spheres matter.
BROADPHASE_CHUNK = 8
#: Broad phase: room for the deformation to bring the body nearer a sphere, as a
#: fraction of the body's height (added to body radius + margin + IDLE_DISTANCE).
BROADPHASE_MOTION_FRAC = 0.5
#: Pops left after the solve: one-frame joint accelerations above this many times the
#: source's largest are low-passed away (solve/depop.py), with these widths in turn (s).
DEPOP_RATIO = 1.4
DEPOP_SIGMAS_S = (0.03, 0.06, 0.12, 0.25)
#: The result's whole change from the source is low-passed over this many samples (a
#: Gaussian's sigma) before the guard (solve/depop.py settle): samples, not seconds, for
#: the jitter it takes out is the iterations' and the leg IK's, sample to sample.
SETTLE_SAMPLES = 1.0
#: ... and a change smaller than this (radians, m) is none: the frame keeps it as it is.
SETTLE_EPS = 1e-9
#: Path detour (solve/path.py): a character travels when its pelvis ends this far (m,
#: scaled) from where it started; its heading is the pelvis' velocity averaged over
#: +-DETOUR_HEADING_S; a detour fades in and out over at least DETOUR_MIN_S.
DETOUR_TRAVEL = 0.5
DETOUR_HEADING_S = 0.25
#: The report's heading change (qa/plausibility.py) compares the pelvis' horizontal
#: velocity averaged over +-HEADING_CHANGE_S, on the frames where the source's pelvis goes
#: at least HEADING_SPEED_FRAC of its median speed (a turn on the spot has no heading).
HEADING_CHANGE_S = 0.1
HEADING_SPEED_FRAC = 0.5
DETOUR_MIN_S = 0.5
#: ... that shortest fade for a shift of at least DETOUR_MIN_SHIFT (m, scaled); a smaller
#: shift fades over a shorter one, in proportion, down to DETOUR_MIN_FRAC of it (a
#: plant the fade crosses has less to take up: path.DETOUR_MIN_SCALES).
DETOUR_MIN_SHIFT = 0.2
DETOUR_MIN_FRAC = 0.5
#: A detour's fades are long enough that its path turns by at most this many degrees from
#: the source's heading (a person steps around at a walk, not sideways at a run), up to
#: RAMP_MAX_S; the body's facing turns with the path (solve/path.py detour_turn).
DETOUR_TURN_MAX_DEG = 25.0
#: A detour is kept only if the moved upper body goes at most this share as deep into
#: the obstacles (summed over frames) as the source did.
DETOUR_KEEP = 0.5
#: The guard (solve/guard.py), the default method's last stage: a result's one-frame
#: joint accelerations above this many times the source's largest count as pops, and
#: broken joints and pops are scaled back toward the source by the largest of these
#: levels that removes them, in up to GUARD_ROUNDS rounds.
GUARD_POP_RATIO = 1.5
GUARD_LEVELS = (0.75, 0.5, 0.25, 0.0)
GUARD_ROUNDS = 8
#: A planted foot sliding more than GUARD_SLIDE (m, scaled) within a plant is a broken
#: motion: the pose is scaled back toward the source there until it slides no more than
#: GOOD_SLIDE, in up to KEEP_PLANT_ROUNDS rounds (solve/guard.py keep_plants).
GUARD_SLIDE = 0.03
#: A plant held in place after the guard (methods/default.py LOCK_PLANTS) may leave the
#: deepest penetration deeper by no more than this (m, scaled).
LOCK_PEN_SLACK = 0.001
#: A foot plant moved as a whole by more than this (m, scaled) over frames far from the
#: obstacles is said in the report's notes.
PLANT_MOVE_NOTE = 0.02
KEEP_PLANT_ROUNDS = 4
#: ... whose fades are doubled up to this many times where they would pop.
KEEP_PLANT_FADE_GROWTH = 3
#: Stance (solve/stance.py): a character that does not travel and is within the clearance
#: of an obstacle on more than this share of its frames moves as a whole, once, by the
#: offset (STANCE_DIRECTIONS directions x lengths in steps of 1/STANCE_STEPS of the
#: deepest missing clearance, up to STANCE_REACH times it) that leaves the least
#: penetration, the shortest among equals, kept if that is at most STANCE_KEEP of the
#: source's. (Up to the clearance alone, STANCE_REACH 1, the three-sphere kick and punch
#: kept 13.7 cm hips drops and 37 cm slides: moving out of one sphere met another.)
#: 0: any contact (issue 14: a still obstacle beside a standing character moves the whole
#: stance, once). The move is tried only where the deformation leaves faults; at 0.5 the
#: spinning kick with a still sphere at its knee near its end (stress.py --seed 7) kept
#: 19.4 cm and a 2.6 cm slide, where the moved stance meets every bound.
STANCE_CONTACT_FRAC = 0.0
STANCE_DIRECTIONS = 16
STANCE_STEPS = 8
STANCE_KEEP = 0.5
STANCE_REACH = 3.0
#: What the default method counts as a fault when it compares two results (a standing
#: character deformed as it stands, or with its whole stance moved): penetration and foot
#: slide beyond these (m, scaled with the character), idle displacement beyond this mean.
GOOD_PENETRATION = 0.01
GOOD_SLIDE = 0.01
#: A slide over this many times GOOD_SLIDE counts twice among a result's faults
#: (methods/default.py BIG_SLIDE_FAULTS).
BIG_SLIDE_RATIO = 3.0
GOOD_IDLE = 0.005

#: Shapes read as obstacles (usd/cover.py): a box or cylinder is covered by one sphere
#: per cell of a grid, cells COVER_CELL_FRAC of its thinnest extent (coarser where that
#: passes COVER_MAX_SPHERES spheres), each sphere through its cell's corners; a capsule by
#: spheres along its axis COVER_CAPSULE_STEP of its radius apart. Relative to the shape.
COVER_CELL_FRAC = 0.1
COVER_MAX_SPHERES = 125
COVER_CAPSULE_STEP = 0.5

#: A sphere moving faster than this (m/s, scaled) sweeps: a body point in it is pushed out
#: across its motion relative to the point, not along the line from its centre
#: (methods/default.py SWEEP_PUSH) ...
SWEEP_SPEED = 0.2
#: ... unless it comes at the point within this share of its radius of straight on.
SWEEP_AXIS_FRAC = 0.05
