"""The default method: clear the obstacles, keep the feet, leave far frames alone.

What it changes relative to the paper's single pass (:func:`usdlattice.methods.paper.deform_paper`):

1. **Time windows.** Only frames where the body comes within the clearance
   (sphere radius + body radius + margin) of an obstacle are deformed at full
   strength; the deformation fades in and out over short smoothstep ramps, and
   each contact episode gets its own lattice (over the joints of that episode
   only). Frames far from every obstacle are left exactly as they were, which
   removes the paper's "unneeded motion" of a static lattice (its §6).
2. **Clearance targets.** For each penetrating bone, the lattice cells holding
   its closest point to the obstacle and its two joints are moved along the
   obstacle's normal by the missing clearance, so the capsule *surface* clears.
3. **Iterate until clear.** After each solve the pose is refit and the feet are
   fixed, the remaining penetration is measured on the result, and the missing
   clearance is added to the targets of the cells involved. It stops when no
   capsule is deeper than the margin, or after ``max_iterations``. A solver is
   cached per fixed-vertex set, so its factorisation is reused whenever an
   iteration only changes target positions, and solves warm-start (with
   ``WARM_ITERATIONS`` local/global steps); where a later iteration left more than an
   earlier one, the earlier is the result (``KEEP_BEST``). Residual corrections are
   over-relaxed by ``GAIN`` (2): ARAP spreads each push over its neighbours, so a
   correction of the bare residual converges slowly (about 35 % per iteration on
   the spinning kick; with the gain, 3 iterations instead of 7).
4. **Feet.** Foot plants are detected in the source (near-ground, slow joints);
   two-bone leg IK puts planted ankles and feet back where they were, with short
   blends around each plant. A plant the deformation pushes, or whose hip it
   moves out of reach, moves as a whole (:func:`usdlattice.solve.ik.plant_offsets`):
   the step lands elsewhere, the foot does not slide while it is down. What a
   pushed plant lacks because its hip cannot reach farther moves the whole body
   at the next iteration (``FOLLOW_GAIN`` of it, smoothed in time, never farther than
   it takes to leave the largest obstacle). Where the deformation carries the hips
   themselves out of a planted leg's reach (an obstacle at the arm or trunk), the hips
   come back within it and the body above them bends instead
   (:func:`usdlattice.solve.ik.hip_hold`, ``HIP_HOLD``): plausibility before clearance.
   The pushes lower the hips by at most ``HIPS_CAP_FRAC`` of the height (``HIPS_CAP``):
   the body above them bends instead of the legs folding.
5. **Anchors and nearness.** Within a window, the lattice cells holding body
   joints that are farther than ``ANCHOR_GAP`` (0.2 m) from every obstacle
   surface at that frame are pinned at rest (unless they carry a target), and
   each joint takes the deformation by its own nearness to the obstacles
   (:func:`_nearness`), so the deformation stays local: the arm that hits the
   sphere moves, the character as a whole does not, and a hand crossing the
   deformed cells at another frame of the window stays put.
6. **Smoothing.** Joint displacements are low-passed in time (Gaussian, sigma
   ``SMOOTH_S`` = 0.04 s) before the refit, so the result adds no jitter.
7. **Joint limits** (:mod:`usdlattice.solve.limits`): the clip's own hinges, twist and
   range of motion, enforced smoothly in time after every refit.
8. **No pops** (:mod:`usdlattice.solve.depop`): around frames whose one-frame joint
   acceleration exceeds ``DEPOP_RATIO`` times the source's largest, the result's local
   offsets from the source are low-passed, after every iteration and at the end; the
   swing feet carry moved plants (:func:`usdlattice.solve.ik.swing_offsets`) and the
   plants are put back with blends as long as the pace needs (:func:`_replant`). Then
   the whole change is low-passed over ``SETTLE_SAMPLES`` samples
   (:func:`usdlattice.solve.depop.settle`, ``SETTLE``), the limits enforced once more
   and the planted ankles put back by the leg IK (:func:`_settled`): the jitter the
   iterations and the leg IK leave from one sample to the next; kept where it clears as
   much.
9. **The guard** (:mod:`usdlattice.solve.guard`), the last stage: where the result
   still bends a hinge the other way than its source, twists a joint over
   ``TWIST_LIMIT_DEG`` or pops over ``GUARD_POP_RATIO``, its change from the source is
   taken back by as little as removes it; a broken pose is never the output. Where it
   takes back a planted leg, the hips above it go back as far, one scale per plant.
   Then, where a planted foot still slides more than ``GUARD_SLIDE`` within a plant,
   the whole pose goes back toward the source there until it slides no more than
   ``GOOD_SLIDE`` (:func:`usdlattice.solve.guard.keep_plants`; on a path detour, only
   beyond ``DETOUR_SLIDE_FACTOR`` times that): a skating foot is a broken motion too.
10. **Step away or walk around** (:func:`deform_default`): where the result as it stands
    has faults, a moved stance (:mod:`usdlattice.solve.stance`) or a path detour
    (:mod:`usdlattice.solve.path`) is tried, and the one with the fewer faults kept;
    where the obstacles a standing character meets move (``STANCE_WINDOW``), the stance
    may also step aside only while they pass, and back (a dodge: the stance's offset
    faded in before the contact and out after, :func:`_window_profile`, its plants moved
    as a detour's are), so that frames far from them stay where they were; between two
    contacts with no far frame between them, a dodge stays aside (``WINDOW_NEAR_GAPS``),
    as a detour does (``path.DETOUR_NEAR_GAPS``);
    where the kept one held its hips back (item 4), the same with the hips free is tried;
    then a brisk detour, and the best detour or dodge with its moved plants from their
    mean push rather than their largest (``MEAN_PLANTS``), then with every fade brisk
    (``BRISK_FADES``); last, where a detour applies, the best detour with its fades
    brisker still (``BRISKER``), and the best run with its lattice targets capped
    (``TARGET_CAP``), then with its hips let down to reach the planted feet, the knees
    bending, before a plant moves (``HOLD_DROP``; on a detour or a dodge with every fade
    brisk too; also where only a hip is out of the range of motion, ``HOLD_DROP_ROM``).
    Penetration left at the trunk of a travelling character counts twice
    (``TRUNK_PEN_FAULTS``).

Everything is deterministic: no random numbers, fixed iteration order.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from usdlattice import constants as K
from usdlattice.solve import broadphase
from usdlattice.solve.arap import precompute_lattice
from usdlattice.solve.depop import settle, smooth_pops
from usdlattice.solve.body import (capsule_penetration, frame_penetration, joint_classes,
                                   min_sphere_gap, rigid_bones, sphere_gaps)
from usdlattice.solve.constraints import Targets
from usdlattice.solve.guard import Held, guard, keep_plants
from usdlattice.solve import path as solve_path
from usdlattice.solve.path import (detour_turn, heading_change, hips_drop, hips_joint,
                                   trunk_detour, turn_matrices)
from usdlattice.solve.stance import stance_shift
from usdlattice.solve.ik import (ancestors, foot_ik, hip_hold, leg_chains, nearest_planted,
                                 plant_offsets, subtree, swing_offsets)
from usdlattice.solve.lattice import build, deform_points
from usdlattice.solve.limits import Limits, local_rotations, spread_in_time
from usdlattice.solve.measure import (acceleration_ratio, foot_plants, idle_frames,
                                      idle_pose_change, plant_slide, spread, whole_body_shift)
from usdlattice.solve.feet import body_height, length_scale
from usdlattice.solve.lowrank import MorePinned
from usdlattice.solve.pose import matrix_to_quat, refit
from usdlattice.solve.skin import fit_skin, joint_reach
from usdlattice.solve.timing import (fade_pace, fade_seconds, frame_kinematics, frame_runs,
                                     peak_kinematics)
from usdlattice.solve.timing import smoothstep as _smoothstep
from usdlattice.types import Motion, Obstacles

from .common import (Deformation, LatticeSolve, animated_mask, body_lattice, ground_height,
                     pinned_vertices, sphere_like)
from .windows import split_where_clear
from .workers import WindowPool

#: Ramp of the temporal blend, seconds (min, max).
RAMP_S = (0.2, 0.5)
#: Blend of foot plants in and out, seconds.
PLANT_BLEND_S = 0.1


#: Standard deviation of the temporal low-pass on joint displacements, seconds.
SMOOTH_S = 0.04


def smooth_in_time(disp: np.ndarray, secs: np.ndarray) -> np.ndarray:
    """Gaussian low-pass of joint displacements along time (truncated at 3 sigma).

    Parameters
    ----------
    disp : (F,J,3) float
    secs : (F,) float

    Returns
    -------
    (F,J,3) float
        Exactly zero on frames farther than 3 sigma from any displaced frame.
    """
    if SMOOTH_S <= 0:
        return disp
    # the zero-padded Gaussian of solve/limits.py: a frame with no displaced frame within
    # 3 sigma sums only zeros, so it stays exactly zero
    return spread_in_time(disp, secs, SMOOTH_S)


#: Body joints farther than this from every obstacle surface (m, scaled with the
#: character: see constants.REFERENCE_HEIGHT) anchor their lattice cells at rest, so the
#: deformation stays local (negative: off).
ANCHOR_GAP = 0.2
#: Joints within this (m, scaled) of an obstacle take the window's deformation in full;
#: beyond IDLE_DISTANCE (0.25 m, scaled) not at all (see _nearness).
NEAR_GAP = 0.1
#: A bone near an obstacle moves its far joint only when the contact is near its middle
#: (see _nearness): an obstacle at the knee moves the knee, not the hip.
NEAR_LEVER = True
#: Share of a plant's shortfall (the push its hip cannot follow) that the whole
#: body moves by at the next iteration.
FOLLOW_GAIN = 0.5


#: Local/global ARAP steps of a warm-started re-solve (the first solve uses ARAP_ITERATIONS).
WARM_ITERATIONS = 2
#: Where the best run still has a fault after every other try (a bound missed, or frames
#: the guard took back: plausibility_faults), it once more with no
#: lattice target's accumulated displacement beyond this many times its window's deepest
#: source penetration (0: not tried): where the hips' hold, the limits or the guard keep
#: taking back what the lattice pushes, the iterations wind its targets up (seed 42's
#: Blender walk with a sphere sweeping past its hand: the hips pushed 2.7 m at the last
#: iteration). Kept by the faults rule, unless it turns the heading round
#: (``HEADING_ROUND_DEG``, _turns_round).
TARGET_CAP = 1.5
#: Last of all, where a fault remains: the best run once more with the hips held (the
#: hold on) and let down to reach a planted foot, the knees bending, by up to
#: ``constants.HOLD_DROP_FRAC`` of the leg's length before a plant moves or the hips are
#: held back in the ground plane (solve/ik.py plant_offsets and hip_hold ``drop``). A
#: standing character's plant lasts the whole clip: moved as a whole to stay in reach of
#: hips pushed aside, it moves every far frame (seed 7's left-handed punch with a sphere
#: sweeping past its hips: its right foot's one plant moved 7.1 cm, idle 9.7 mm; the hips
#: let down, idle 0.45 mm).
HOLD_DROP = True
#: The let-down is also tried where no bound is missed but the joint farthest out of the
#: range of motion is a leg's hip (a leg stretched under hips that moved), and kept where
#: it leaves the range by ``ROM_NOTE_DEG`` less with no bound missed.
HOLD_DROP_ROM = True
#: Residual corrections go to vertices that already carry targets when they can.
REUSE = True
#: Over-relaxation of the residual corrections (iterations after the first).
GAIN = 2.0
#: Newly pinned lattice vertices update the cached factor (solve/lowrank.py) instead
#: of re-factorising.
LOW_RANK = True
#: Enforce the clip's own joint limits after every refit (solve/limits.py).
LIMITS = True
#: Low-pass the result's offsets around its pops (solve/depop.py): at the end, and with
#: DEPOP_IN_LOOP after every iteration too (the next one measures the smoothed pose), the
#: leg IK then putting the plants back (DEPOP_IK).
DEPOP = True
DEPOP_IN_LOOP = True
DEPOP_IK = True
#: The swing foot carries a moved plant's offset to the next plant (ik.swing_offsets).
SWING_CARRY = True
#: What the swing foot carries is only what the plants' offsets add to the whole body's
#: move (on a path detour the whole body, swing feet too, moves with the path: carrying
#: the whole offset on top flung the swing foot 30 cm beyond both plants).
CARRY_EXCESS = True
#: The final re-plant carries each plant's error across the swings around it instead of
#: pulling the foot in over the blends (which popped at toe-off).
REPLANT_CARRY = True
#: A standing character that stays in an obstacle moves as a whole, once (solve/stance.py).
STANCE_SHIFT = True
#: Where the obstacles it meets move (a sphere sweeping past), it may also step aside
#: only while they pass, and back (a dodge, _window_profile): moved for the whole clip,
#: seed 7's spinning kick stood 25.8 cm aside on every frame for a sphere that passes its
#: head (idle 258 mm; stepping aside for the pass, 26.7 mm).
STANCE_WINDOW = True
#: A step aside stays aside between two contacts when no frame between them is far from
#: the obstacles (farther than IDLE_DISTANCE): there is no far frame to leave alone, and
#: stepping back and out again adds two fades (seed 11's spinning kick with a sphere
#: sweeping past its right hand stepped 37.5 cm aside and back three times in 2.4 s, all
#: of it near the sphere: mean acceleration 1.28x).
WINDOW_NEAR_GAPS = True
#: Before the guard, every joint's change of local transform is low-passed over
#: ``SETTLE_SAMPLES`` samples (solve/depop.py settle), within the limits once more
#: (``SETTLE_LIMIT``) and with the planted ankles put back by the leg IK (_settled); kept
#: where it clears as much. The iterations and the leg IK leave a sample-to-sample jitter
#: in the change that adds to the mean acceleration and sets off the guard's pops (seed
#: 14's three-sphere CMU walk at 120 fps: a mean acceleration of 1.26x, 1.20x once
#: low-passed). Low-passed within the loop instead (the next iteration pushing the
#: low-passed pose), five cases more met every bound of the stress run and five fewer.
SETTLE = True
SETTLE_LIMIT = True
#: The last stage scales broken joints and pops back toward the source (solve/guard.py).
GUARD = True
#: Where the guard moved feet off their plants, the leg IK once more, guarded in turn.
REGUARD = True
#: Last: a planted foot that still slides beyond GUARD_SLIDE takes the pose back toward
#: the source there (solve/guard.py keep_plants); on a path detour only beyond
#: DETOUR_SLIDE_FACTOR times that (going back toward the source takes back the path).
KEEP_PLANTS = True
DETOUR_SLIDE_FACTOR = 2.0
#: Then, a plant that still slides beyond GOOD_SLIDE is held in place by the leg IK
#: (_lock_plants), guarded, and kept where that slides less without clearing less.
LOCK_PLANTS = True
#: The joint limits once more, smoothly, after the last low-pass of pops (which blends
#: rotations that were each within them into ones that need not be).
DEPOP_LIMIT = True
#: ... its place taken again as the middle of where the ankles went, this many times
#: (a frame whose leg cannot reach stays short: the plant moves toward what they reach).
LOCK_PASSES = 3
#: ... and no leg stretched nearer straight than this fraction of its length unless it
#: already was (near straight, a small move of the ankle swings the knee far: a pop).
LOCK_STRAIGHT = 0.01
#: The deformation lowers the hips no more than HIPS_CAP_FRAC of the height.
HIPS_CAP = True
#: An obstacle a detour applies to (at the trunk, or with path.LEG_DETOUR in the legs'
#: way, of a travelling character): penetration left in it counts this many times among
#: the faults.
TRUNK_PEN_FAULTS = 2
#: ... and weighs that many times in how far the bounds are missed (_pick's tie-break).
TRUNK_PEN_WEIGHT = False
#: ... and counts once more where the result leaves more than this share of the source's
#: deepest penetration: it does not avoid at all (a 3 m boulder on a walk's path, walked
#: through with 2.85 m left, had one fault fewer than walking round it once its slide was
#: held).
UNAVOIDED_FRAC = 0.5
#: A path detour that leaves deeper penetration (beyond its bound) than the best run so
#: far is not kept.
DETOUR_CLEARS = True
#: Obstacles at a travelling character's trunk or in its legs' way may shift its path
#: sideways (solve/path.py): tried after the deformation as it stands, kept when more
#: plausible.
PATH_DETOUR = True
#: Where the detour still misses a bound, a brisk one is tried too (path.trunk_detour
#: ``brisk``: fades as fast as the speed and acceleration bounds allow, over at least
#: ``BRISK_DETOUR_MIN_S``), kept when it has fewer faults: its fades move fewer frames far
#: from the obstacles (cases meeting every bound over the six stress seeds 110 -> 125,
#: none fewer; fading every detour that fast also gave 125, but put three three-sphere
#: walks' mean acceleration at 1.29-1.60x: docs/stress-history.md).
BRISK_DETOUR = True
#: Hips carried out of their planted legs' reach are held back (ik.hip_hold).
HIP_HOLD = True
#: The body's shift toward plants its legs cannot reach stays within the largest
#: obstacle's radius plus the body's and the margin (where the hips are held back it
#: would otherwise grow every iteration).
CAP_FOLLOW = True
#: The result is the iteration that left the least penetration (where pushing on made
#: it worse: hips held, limits holding the body back), not merely the last.
KEEP_BEST = True
#: A dodge or a detour of which the result keeps less than this share (its whole-body
#: move in the ground plane, at most) is said as taken back (the report's notes).
EDIT_KEPT_FRAC = 0.5
#: What a hips drop over HIPS_DROP_FRAC of the height counts among the faults.
HIPS_FAULTS = 2
#: A foot slide over BIG_SLIDE_RATIO times its bound counts twice among the faults: a 5 cm
#: slide is a broken step, not a near miss (seed 7's Bandai walk with a sweep at its
#: hand: its hips freed slid 5.4 cm, one fault fewer than its held run's 1.5 cm slide
#: with frames the guard took back).
BIG_SLIDE_FAULTS = True
#: The fastest joint and the largest one-frame acceleration (over 1.5x the source's)
#: count among the faults too, as the other bounds of issue 14 do.
SPEED_FAULTS = True
#: On a path detour, a plant no place of which the hip reaches on every frame goes where
#: the hip is least out of reach at its worst frame (solve/ik.py plant_offsets minimax).
PLANT_MINIMAX = True
#: Where the best detour or step aside still misses a bound, it is tried once more with
#: each moved plant starting from its mean push rather than its largest
#: (ik.plant_offsets ``mean``), and kept by the faults rule.
MEAN_PLANTS = True
#: Where the best run is a detour or a step aside that still misses a bound after every
#: other try, it is tried once more with every fade at the brisk pace (``BRISK_SPEED_FRAC``,
#: ``BRISK_ACCEL_FRAC``; the deformation's, the detour's or dodge's, the plants' blends,
#: the guard's), kept by the faults rule unless a foot slides farther.
BRISK_FADES = True
#: Where an obstacle the body meets moves (a sphere sweeping past, faster than
#: ``constants.SWEEP_SPEED``) and the run as it stands has a fault: it once more with the
#: body pushed out of a moving sphere across the sphere's motion relative to the body
#: point (_sweep_push), not along the line from its centre, which shoves a limb ahead of
#: a sphere that keeps coming. Where that has fewer faults, every edit tried after it
#: (stance, detour and the last tries) pushes so too. Pushing so in every run lost two
#: cases of the stress run that met every bound (seed 14's and seed 3's three-sphere CMU
#: walks: a mean acceleration of 1.31x, an idle displacement of 22.1 mm), so it is a try.
SWEEP_PUSH = True
#: Where the skin is the body, a fade's length carries the skin's own depth in the
#: obstacles (plus the margin), not the overlap of the capsules that hold each bone's skin
#: (a broad phase, wider than the skin): on CesiumMan with a sphere sweeping past its
#: head, that overlap is 46 cm where the skin is 16.4 cm deep, the margin included.
SKIN_CARRY = True
#: Where a detour applies and the best run still has a fault after every other try (a
#: bound missed, or frames the guard took back), the best detour once more with its brisk
#: fades adding up to BRISKER_ACCEL_FRAC of the performer's largest acceleration
#: (BRISK_ACCEL_FRAC's share keeps within the bound by construction; this one is judged
#: by the measured bounds), kept by the faults rule.
BRISKER = True
#: Two plants of a foot whose offsets differ by more than the performer's fastest joint
#: covers in the gap between them take one offset (ik.plant_offsets).
PLANT_JUMP = True


def _joint_gap(P, centers, radii, body_radius):
    """Gap between each joint's body surface and the nearest obstacle, ``(F,J)`` m."""
    if centers.shape[1] == 0:
        return np.full(P.shape[:2], np.inf)
    d = np.linalg.norm(P[:, :, None, :] - centers[:, None, :, :], axis=-1)
    g = d - radii[:, None, :] - body_radius
    g = np.where(radii[:, None, :] > 0, g, np.inf)
    return g.min(axis=2)


def _nearness(jgap, bones, g, t=None):
    """Per-frame, per-joint weight of the deformation: 1 near an obstacle, 0 far.

    A window's lattice is static, so at the frames of its ramps it would also
    move body parts that pass through its deformed cells far from any obstacle
    (the paper's "unneeded motion", inside one window). Each joint takes the
    deformation in full while it, or a bone it ends, is within ``NEAR_GAP`` of an
    obstacle, and not at all beyond ``IDLE_DISTANCE``, with a smoothstep between.

    Parameters
    ----------
    jgap : (F,J) float
        Joint gaps (:func:`_joint_gap`), in units of a ``REFERENCE_HEIGHT`` character.
    bones : (B,2) int
    g : (F,B,S) float
        Capsule gaps (:func:`usdlattice.solve.body.sphere_gaps`).
    t : (F,B,S) float, optional
        Where along each bone (0 at its first joint, 1 at its second) it comes nearest
        each sphere; with it a bone's gap counts in full for the end nearer that point
        and, past the bone's middle half, less and less for the other
        (``NEAR_LEVER``).

    Returns
    -------
    (F,J) float
    """
    jg = jgap.copy()
    if g.size:
        if t is None:
            ga = gb = g.min(axis=2)  # (F,B)
        else:
            # the end nearer the contact moves the contact point most: the far end counts
            # the bone's gap only while the contact is within the bone's middle half
            lever = K.IDLE_DISTANCE - NEAR_GAP
            ga = (g + lever * np.clip(2 * t - 1, 0, 1)).min(axis=2)
            gb = (g + lever * np.clip(1 - 2 * t, 0, 1)).min(axis=2)
        for b, (i, j) in enumerate(bones):
            np.minimum(jg[:, i], ga[:, b], out=jg[:, i])
            np.minimum(jg[:, j], gb[:, b], out=jg[:, j])
    return _smoothstep((K.IDLE_DISTANCE - jg) / (K.IDLE_DISTANCE - NEAR_GAP))


def _along(P, bones, centers):
    """Parameter along each bone of its point nearest each sphere centre, ``(F,B,S)`` in [0,1]."""
    A = P[:, bones[:, 0]][:, :, None, :]
    AB = (P[:, bones[:, 1]] - P[:, bones[:, 0]])[:, :, None, :]
    AC = centers[:, None, :, :] - A
    den = np.maximum(np.sum(AB * AB, axis=-1), 1e-24)
    return np.clip(np.sum(AC * AB, axis=-1) / den, 0.0, 1.0)


def temporal_weights(active: np.ndarray, gap: np.ndarray, secs: np.ndarray,
                     depth: np.ndarray | None = None, speed=0.0, accel=0.0,
                     fracs=None) -> np.ndarray:
    """Per-frame blend weight of the deformation.

    1 on active frames; outside them a smoothstep ramp whose length is the time
    until the body is farther than ``IDLE_DISTANCE`` from every obstacle, clamped
    to ``RAMP_S``, or, when longer, the time the run's largest displacement needs to
    fade in and out at the performer's own pace
    (:func:`usdlattice.solve.timing.ramp_seconds`, at most ``RAMP_MAX_S``): a larger
    detour starts earlier and ends later.

    Parameters
    ----------
    active : (F,) bool
    gap : (F,) float
        Body-to-obstacle gap of the source (m, in units of a ``REFERENCE_HEIGHT`` character).
    secs : (F,) float
        Sample times in seconds.
    depth : (F,) float, optional
        Displacement the deformation must carry at each frame (the missing clearance;
        m, same units as ``gap``); without it the ramps do not depend on it.
    speed, accel : float or (F,) float
        The source's fastest joint (m/s) and largest joint acceleration (m/s^2), same
        units: per frame (:func:`usdlattice.solve.timing.frame_kinematics`), the largest
        within ``RAMP_MAX_S`` of a run counts for its ramps.
    fracs : (2,) float, optional
        The shares of them a ramp may add (default ``RAMP_SPEED_FRAC``,
        ``RAMP_ACCEL_FRAC``; ``BRISK_FADES`` gives the brisk ones).

    Returns
    -------
    w : (F,) float
    """
    F = len(active)
    w = active.astype(float)
    if not np.any(active):
        return w
    idx = np.flatnonzero(active)
    # edges of active runs
    starts = idx[np.r_[True, np.diff(idx) > 1]]
    ends = idx[np.r_[np.diff(idx) > 1, True]]
    for s, e in zip(starts, ends):
        carry = 0.0 if depth is None else float(np.max(depth[s:e + 1]))
        around = (secs >= secs[s] - K.RAMP_MAX_S) & (secs <= secs[e] + K.RAMP_MAX_S)
        v_ref = float(np.max(np.broadcast_to(speed, (F,))[around]))
        a_ref = float(np.max(np.broadcast_to(accel, (F,))[around]))
        need = fade_seconds(carry, v_ref, a_ref, fracs=fracs)
        for edge, step in ((s, -1), (e, 1)):
            # ramp length: until the gap exceeds IDLE_DISTANCE, within RAMP_S
            j = edge
            while 0 <= j + step < F and gap[j + step] < K.IDLE_DISTANCE:
                j += step
            t_far = abs(secs[j] - secs[edge])
            ramp = max(float(np.clip(t_far, *RAMP_S)), need)
            fr, b = _ramp(secs, edge, step, ramp)
            w[fr] = np.maximum(w[fr], b)
    return w


def _hold_weights(P, parents, chains, scale):
    """Per joint, the share of the hips' hold (:func:`usdlattice.solve.ik.hip_hold`) it
    takes, ``(J,)``: the legs and every ancestor of a hip all of it, the rest of the body
    less the farther it is from the hips (none beyond ``HOLD_REACH``, scaled)."""
    J = P.shape[1]
    w = np.zeros(J)
    hips = [h for h, _, _ in chains]
    for h in hips:
        w[subtree(parents, h)] = 1.0
        w[ancestors(parents, h)] = 1.0
    centre = P[:, hips].mean(axis=1)
    d = np.linalg.norm(P - centre[:, None], axis=-1).mean(axis=0)
    fall = np.clip(1.0 - d / (K.HOLD_REACH * scale), 0.0, 1.0)
    return np.where(w > 0, w, fall)


def _ramp(secs, edge, step, T):
    """The frames beyond ``edge`` (going by ``step``, -1 or 1) closer than ``T`` seconds to
    it, and a smoothstep fade over them, from 1 at the edge to 0 at ``T``."""
    fr = []
    k = edge + step
    while 0 <= k < len(secs) and abs(secs[k] - secs[edge]) < T:
        fr.append(k)
        k += step
    fr = np.asarray(fr, np.int64)
    return fr, _smoothstep(1.0 - np.abs(secs[fr] - secs[edge]) / T)


class _Window:
    """One contact episode: its frames, lattice, targets and cached solvers."""

    def __init__(self, frames, P, in_body, settings, up, ground, body_radius=None):
        self.frames = frames
        sel = P[frames][:, in_body]
        # the box of the body: each joint padded by its own body radius (one radius for
        # capsules; a fitted skin's reach differs per joint), the bottom on the ground
        r = np.asarray(settings.body_radius if body_radius is None else body_radius, float)
        if r.ndim:
            r = r.reshape(-1)[in_body][None, :, None]
        lo, hi = (sel - r).reshape(-1, 3).min(0), (sel + r).reshape(-1, 3).max(0)
        lo[up] = sel[..., up].min()
        self.lat = build(lo, hi, settings.cell_size, up, ground, pad=2 * settings.cell_size,
                         max_vertices=settings.max_vertices)
        self.V = self.lat.vertices()
        self.disp = {}          # vertex -> accumulated displacement (3,)
        self.solvers = {}       # frozenset(fixed) -> solver
        self.U = self.V.copy()
        self.settings = settings
        self.factorisations = 0
        self.ground_pins = None
        self.anchors = np.zeros(0, np.int64)
        self.dirty = False
        self.solves = 0
        self.iterations = 0     # iterations that gave this window new targets
        self.spheres = np.zeros(0, np.int64)  # the spheres near its frames (broad phase)
        self.updates = 0        # low-rank updates of the cached factor (new pins)
        self.cap = 0.0          # largest accumulated target displacement (0: none; TARGET_CAP)

    def set_anchors(self, pts):
        """Pin (at rest) the cells holding these rest-space points, unless targeted."""
        if len(pts):
            corners, _ = self.lat.locate(np.asarray(pts).reshape(-1, 3))
            self.anchors = np.unique(corners.ravel())

    def add(self, corners, vec, reuse=False):
        """Add ``vec`` to the targets of ``corners`` (farthest wins within one call).

        With ``reuse``, corners that already carry a target take the correction alone
        when there are any, so the fixed set (and the factorisation) stays the same.
        """
        if reuse:
            have = [c for c in corners if int(c) in self.disp]
            if have:
                corners = have
        for c in corners:
            c = int(c)
            self._pending.setdefault(c, []).append(vec)

    def begin(self):
        self._pending = {}

    def commit(self):
        changed = bool(self._pending)
        self.dirty = self.dirty or changed
        cap = self.cap
        for c, vecs in self._pending.items():
            vecs = np.asarray(vecs)
            best = vecs[np.argmax(np.linalg.norm(vecs, axis=1))]
            d = self.disp.get(c, np.zeros(3)) + best
            if cap > 0.0:
                n = float(np.linalg.norm(d))
                if n > cap:
                    d = d * (cap / n)
            self.disp[c] = d
        self._pending = {}
        return changed

    def solve(self):
        if not self.disp:
            self.U = self.V.copy()
            return
        idx = np.array(sorted(self.disp), dtype=np.int64)
        if self.ground_pins is None:
            self.ground_pins = np.union1d(pinned_vertices(self.lat, self.settings), self.anchors)
        bottom = self.ground_pins
        pinned = np.setdiff1d(bottom, idx)
        fixed = np.concatenate([idx, pinned])
        key = fixed.tobytes()
        if key not in self.solvers:
            prev = next(iter(self.solvers.values()), None)
            base = getattr(prev, "base", prev)
            if LOW_RANK and base is not None and MorePinned.applies(base, fixed):
                # new pins on the cached factor (solve/lowrank.py), no re-factorisation
                self.solvers = {key: MorePinned(base, fixed)}
                self.updates += 1
            else:
                self.solvers = {key: precompute_lattice(self.lat, fixed,
                                                        solver=self.settings.solver)}
                self.factorisations += 1
        solver = self.solvers[key]
        # later solves start from the previous one: fewer local/global steps suffice
        solver.iterations = K.ARAP_ITERATIONS if self.solves == 0 else WARM_ITERATIONS
        self.solves += 1
        self.dirty = False
        tgt = self.V[idx] + np.array([self.disp[i] for i in idx])
        # keep targets on or above the ground
        up = self.lat.up
        floor = self.lat.origin[up] if self.settings.ground_heights is None else \
            self.settings.ground_heights.height(tgt)
        tgt[:, up] = np.maximum(tgt[:, up], floor)
        bc = np.concatenate([tgt, self.V[pinned]])
        U0 = self.U.copy()
        U0[fixed] = bc
        self.U = solver.solve(bc, U0)
        self.idx, self.pinned, self.tgt = idx, pinned, tgt


def deform_default(motion: Motion, obstacles: Obstacles, settings, anim_to_skel=None,
                   progress=None) -> Deformation:
    """Deform with the default method (see the module docstring).

    The motion is deformed as it stands first. Where that result is not one a TD would
    keep (:func:`plausibility_faults`), and the character either stands in place with its
    body in an obstacle (on more than ``STANCE_CONTACT_FRAC`` of its frames, 0 by default)
    (:func:`usdlattice.solve.stance.stance_shift`: the whole stance is moved once; where
    the obstacles it meets move, also the same offset for the contact only,
    ``STANCE_WINDOW``) or
    travels into an obstacle at its trunk or in its legs' way
    (:func:`usdlattice.solve.path.trunk_detour`: its path bends around it), the method runs again with that edit, and the result with the
    fewer faults is kept (the one as it stands when even; among as many faults, the one
    that misses its bounds by less). Where the kept result held its hips within reach of
    planted feet (:func:`usdlattice.solve.ik.hip_hold`), the same edit runs once more with
    the hips free, and is kept if it has fewer faults and, where the held run clears,
    clears too. Where a detour applies and the best still misses a bound, a brisk detour
    (fading as fast as the speed and acceleration bounds allow: ``BRISK_DETOUR``) is tried
    the same way, with its hips held and then free. Where the best is then a detour or a
    step aside that still misses a bound, it runs once more with each moved plant
    starting from its mean push (``MEAN_PLANTS``), then with every fade brisk
    (``BRISK_FADES``), each kept likewise unless a foot then slides beyond its bound or
    farther than in the best. Last, where a fault remains (a bound missed, or frames the
    guard took back): where a detour applies, the best detour (a brisk one where the best
    is not a detour) with its fades adding up to ``BRISKER_ACCEL_FRAC`` of the performer's
    largest acceleration (``BRISKER``), then the best run with no lattice target beyond
    ``TARGET_CAP`` times its window's deepest source penetration, each kept likewise (the
    capped run not where it turns the heading round: ``HEADING_ROUND_DEG``), then the best
    run with its hips held and let down to reach the planted feet, the knees bending,
    before a plant moves (``HOLD_DROP``), and on a detour or a step aside that with every
    fade brisk too, each kept likewise; the first of those also where no bound is missed
    but a leg's hip is the joint farthest out of the clip's range of motion, kept there
    where it leaves the range by ``ROM_NOTE_DEG`` less (``HOLD_DROP_ROM``).

    Parameters
    ----------
    motion : Motion
    obstacles : Obstacles
    settings : usdlattice.methods.Settings
    anim_to_skel : (A,) int, optional
    progress : callable(stage, done, total), optional

    Returns
    -------
    Deformation
    """
    t0 = time.perf_counter()
    res = _deform(motion, obstacles, settings, anim_to_skel, progress,
                  stance="check" if STANCE_SHIFT else None,
                  detour="check" if PATH_DETOUR else None)
    res = _pick(motion, obstacles, settings, anim_to_skel, progress, res, t0)
    drop, height = _hips_drop(motion, res)
    if drop > K.HIPS_DROP_FRAC * height:
        res.notes.append(f"the hips drop {drop * 100:.1f} cm below the source's (more than "
                         f"{K.HIPS_DROP_FRAC * 100:g} % of the {height * 100:.0f} cm height): "
                         "the body ducks under the obstacles there (no edit tried, a moved "
                         "stance or a path detour where one applies, kept the hips up with "
                         "fewer faults)")
    note = _pace_note(motion, res)
    if note:
        res.notes.append(note)
    return res


def _sweep_push(w, nn, depth, n, v_sphere, v_point, slow):
    """The way out of a moving sphere and how far (``SWEEP_PUSH``): across the sphere's
    motion relative to the body point, by what puts the point on the sphere's surface that
    way (``sqrt(R^2 - w_par^2) - |w_perp|``, ``R`` the gap's full radius: level with the
    centre, out of the tube the sphere sweeps), rather than along the line from its centre,
    which shoves the point ahead of a sphere that keeps coming. ``(n, depth)`` as given
    where the sphere is slow against the point or comes straight at it.

    Parameters
    ----------
    w : (3,) float
        The point less the sphere's centre; ``nn`` its length.
    depth : float
        How deep the point is (the margin included).
    n : (3,) float
        The radial way out.
    v_sphere, v_point : (3,) float
        The sphere's velocity and the point's in the source (m/s).
    slow : float
        m/s: a relative speed under this is no sweep.

    Returns
    -------
    n : (3,) float
    depth : float
    """
    if np.linalg.norm(v_sphere) <= slow:
        return n, depth
    v = v_sphere - v_point
    vn = float(np.linalg.norm(v))
    if vn <= slow:
        return n, depth
    v = v / vn
    along = float(w @ v)
    perp = w - along * v
    pn = float(np.linalg.norm(perp))
    R = nn + depth
    if pn < K.SWEEP_AXIS_FRAC * R:       # straight at it: no side to choose
        return n, depth
    return perp / pn, max(float(np.sqrt(max(R * R - along * along, 0.0))) - pn, 0.0)


def _pace_note(motion: Motion, res: Deformation) -> str | None:
    """The note of a result busier than its performer: its body joints' mean acceleration
    over ``ACCEL_RATIO_MAX`` times the source's, with how far and over which times the
    pose moves (its change less each frame's whole-body move in the ground plane,
    :func:`usdlattice.solve.measure.idle_pose_change`, over ``GOOD_SLIDE``); ``None``
    within the bound."""
    P, R = motion.positions, res.world[:, :, 3, :3]
    body = _body(res)
    secs = motion.times / float(motion.tcps)
    scale = length_scale(P[:, body], motion.up, res.ground)
    ratio = acceleration_ratio(P[:, body], R[:, body], secs, K.ACCEL_FLOOR * scale)
    if ratio <= K.ACCEL_RATIO_MAX:
        return None
    pose = idle_pose_change(R - P, body, motion.up).max(axis=1)
    fr = np.flatnonzero(pose > K.GOOD_SLIDE * scale)
    where = (f": the pose moves by up to {pose.max() * 100:.1f} cm from time "
             f"{motion.times[fr[0]]:g} to {motion.times[fr[-1]]:g}") if fr.size else ""
    return (f"the motion is busier than the performer's: its mean joint acceleration is "
            f"{ratio:.2f}x the source's (over {K.ACCEL_RATIO_MAX:g}x){where}")


def _hips_drop(motion: Motion, res: Deformation):
    """How far (m) the result's hips come below the source's at most, and the height."""
    P, R = motion.positions, res.world[:, :, 3, :3]
    body = _body(res)
    _, drop = hips_drop(P, R, motion.parents, body, motion.up)
    return drop, body_height(P[:, body], motion.up, res.ground)


def _pick(motion, obstacles, settings, anim_to_skel, progress, res, t0):
    """The first result, or the one with the fewer faults among it and the edits its
    ``stance`` and ``detour`` checks allow (where an obstacle the body meets moves and the
    first result has a fault, first of all it with the body pushed out across the
    obstacles' motion, ``SWEEP_PUSH``: where that has fewer faults, every edit after it
    pushes so too); then, where the best of those held its hips
    within reach of the plants, the same edit with the hips free; then, where a detour
    applies and the best still misses a bound, a brisk detour (``BRISK_DETOUR``), and it
    with the hips free; then, where the best is a detour or a step aside that still misses
    a bound, it with its plants from their mean push (``MEAN_PLANTS``), then with every
    fade brisk (``BRISK_FADES``); last, where a fault remains, the best detour with its
    fades brisker still where a detour applies (``BRISKER``), then the best run with its
    lattice targets capped (``TARGET_CAP``; see :func:`deform_default`), then the best
    run with its hips let down to reach the plants (``HOLD_DROP``; also where no bound is
    missed but a hip is the joint farthest out of the range of motion, ``HOLD_DROP_ROM``),
    and on a detour or a step aside that too with every fade brisk."""
    tries = []
    if res.stance.get("eligible"):
        if STANCE_WINDOW and res.stance.get("moving"):
            tries.append({"stance": "window"})
        tries.append({"stance": "search"})
    if res.detour.get("eligible"):
        tries.append({"detour": "apply"})
    across = SWEEP_PUSH and res.sweeps
    if not (tries or res.hold.get("frames") or (HOLD_DROP_ROM and _hip_out(res)) or across):
        return res
    best, best_kw, kept = res, {}, "as_it_stands"
    # an obstacle a detour applies to (at the trunk or in the legs' way of a travelling
    # character): a run left in it counts its penetration twice (issue 14: step around,
    # do not fold), a detour too (one whose plants took it back toward the source did not
    # step around either)
    trunk = bool(res.detour.get("eligible"))
    best_r = []     # the best run's measures over their bounds (plausibility_faults)
    best_f = plausibility_faults(motion, res, obstacles, settings, trunk=trunk,
                                 ratios_out=best_r)
    faults = {"as_it_stands": int(best_f[0])}
    P = motion.positions
    body = _body(res)
    scale = length_scale(P[:, body], motion.up, res.ground)

    def consider(kw, held=None, rom=False):
        """Run the edit ``kw`` and keep it when it beats the best so far; ``held``: the
        run whose hips were held, for a run with them free (default: the best so far);
        ``rom``: also when neither misses a bound and it leaves the clip's range of
        motion by ``ROM_NOTE_DEG`` less."""
        nonlocal best, best_f, best_kw, kept, best_r
        alt = _deform(motion, obstacles, settings, anim_to_skel, progress, **kw)
        if alt is None:     # the stance found no offset
            return None
        rat = []
        f = plausibility_faults(motion, alt, obstacles, settings, trunk=trunk, ratios_out=rat)
        name = ("stance_window" if kw.get("stance") == "window" else
                "stance_moved" if "stance" in kw else "path_detour_brisk"
                if kw.get("detour") == "brisk" else "path_detour" if "detour" in kw
                else "as_it_stands") + ("_hips_free" if "hold" in kw else "") + \
            ("_mean_plants" if kw.get("mean_plants") else "") + \
            ("_brisk_fades" if kw.get("brisk_fades") else "") + \
            ("_brisker" if kw.get("brisker") else "") + \
            ("_capped" if kw.get("target_cap") else "") + \
            ("_hips_let_down" if kw.get("drop") else "") + \
            ("_across_sweeps" if kw.get("across") else "")
        faults[name] = int(f[0])
        ref = best if held is None else held
        if "hold" in kw and _deepest(ref) <= K.GOOD_PENETRATION * scale < _deepest(alt):
            # the hips are freed to clear what their hold kept in the obstacles: where the
            # held run clears, a freed one that does not has no reason to win (the
            # Blender walk's ball: freed, a slide took the detour back and it walked
            # 22.9 cm into the ball). Where neither clears, the faults decide (a freed
            # run that avoids nothing counts one more: UNAVOIDED_FRAC)
            return alt
        if DETOUR_CLEARS and "detour" in kw and \
                _deepest(alt) > max(_deepest(best), K.GOOD_PENETRATION * scale):
            # a detour is there to clear what is on the path: one that leaves deeper
            # penetration than the best so far (its slides taken back toward the source)
            # does not win on its other faults (seed 7's Bandai walk with a sphere
            # sweeping after it: 28.3 cm left and a 3.9 cm slide, against 14.7 cm)
            return alt
        if kw.get("target_cap") and _turns_round(motion, alt.world, best.world, _body(alt),
                                                   scale):
            # a capped run can clear by shoving the pelvis round (seed 21's CMU walk with
            # a sphere sweeping at its hand: every bound met, its heading turned by 174
            # degrees): not kept
            return alt
        last = kw.get("mean_plants") or kw.get("brisk_fades") or kw.get("brisker") or \
            kw.get("target_cap") or kw.get("drop")
        if last and rat and best_r and rat[1] > max(best_r[1], 1.0):
            # the last tries (plants nearer the source, brisk and brisker fades, capped
            # targets) move fewer far frames: not at the cost of a foot sliding beyond its
            # bound, or farther than it did (seed 14's Bandai walk with a sphere at its
            # knee: 17.3 mm of idle traded for a 2.2 cm slide)
            return alt
        if f < best_f or (rom and f[0] == 0 == best_f[0] and alt.rom.get("deg", 0.0) <
                           best.rom.get("deg", 0.0) - K.ROM_NOTE_DEG):
            best, best_f, best_kw, kept, best_r = alt, f, kw, name, rat
        return alt

    base = {}
    if across and best_f[0] > 0:
        # an obstacle the body meets moves: the run as it stands with the body pushed out
        # across its motion (SWEEP_PUSH); where that has fewer faults, every try after it
        # pushes so too
        consider({"across": True})
        base = {"across": True} if best_kw.get("across") else {}
    for kw in tries:
        if best_f[0] == 0:
            break
        consider(dict(kw, **base))
    if best_f[0] > 0 and best.hold.get("frames"):
        # the best so far, with the hips free to leave the plants
        consider(dict(best_kw, hold=False))
    if BRISK_DETOUR and res.detour.get("eligible") and best_f[0] > 0:
        # a detour that fades as fast as the bounds allow, and it with the hips free
        brisk = consider(dict({"detour": "brisk"}, **base))
        if brisk is not None and best_f[0] > 0 and brisk.hold.get("frames"):
            consider(dict({"detour": "brisk", "hold": False}, **base), held=brisk)
    if MEAN_PLANTS and best_f[0] > 0 and _aside(best_kw):
        # the best detour or step aside with its moved plants where the hip is in the
        # middle of each rather than at its end: the swings into them, often over frames
        # far from the obstacles, carry less
        consider(dict(best_kw, mean_plants=True))
    if BRISK_FADES and best_f[0] > 0 and _aside(best_kw):
        # last, the best detour or step aside with every fade as fast as the bounds allow
        # (the deformation's, the plants' blends, the guard's and keep_plants' too, and
        # its detour brisk). Not on a body deformed as it stands: there the bounds let a
        # fast fade shove the whole body back and forth (seed 21's CMU walk with a sweep
        # at its hand from the first frame: every bound met, the pelvis going backwards,
        # its heading turned by 176 degrees)
        consider(dict(best_kw, brisk_fades=True))
    if BRISKER and res.detour.get("eligible") and best_f[0] > 0:
        # last, where a detour applies and a fault remains after every try: the best
        # detour (or a brisk one) with its fades brisker still, the measured bounds
        # judging what the brisk pace's share no longer guarantees
        consider(dict(best_kw if "detour" in best_kw else base, detour="brisk", brisker=True))
    if TARGET_CAP > 0 and best_f[0] > 0:
        # last, where a fault remains: the best run with its lattice targets capped (the
        # iterations no longer wind up what the hips' hold or the guard take back)
        consider(dict(best_kw, target_cap=TARGET_CAP))
    if HOLD_DROP and res.hold and (best_f[0] > 0 or (HOLD_DROP_ROM and _hip_out(best))):
        # last, where a fault remains or a leg's hip leaves the range of motion: the best
        # run with its hips held and let down to reach the plants (the knees bend) before
        # a plant moves or the legs stretch under them
        consider(dict({k: v for k, v in best_kw.items() if k != "hold"}, drop=True),
                 rom=HOLD_DROP_ROM)
        if best_f[0] > 0 and _aside(best_kw) and not best_kw.get("brisk_fades"):
            # and on a detour or a step aside, with every fade brisk too
            consider(dict({k: v for k, v in best_kw.items() if k not in ("hold", "drop")},
                          drop=True, brisk_fades=True))
    # the runs tried and not kept, and the faults measured (the kept run's own stages
    # overlap, so its wall time is taken out, not their sum)
    best.timings["tries"] = time.perf_counter() - t0 - best.run_s
    best.edits = {"kept": kept, "faults": faults}
    return best


def _hip_out(res: Deformation) -> bool:
    """Whether the joint of ``res`` farthest out of the clip's range of motion is a leg's
    hip, by over ``ROM_NOTE_DEG`` (``HOLD_DROP_ROM``)."""
    return bool(res.rom.get("hip")) and res.rom.get("deg", 0.0) > K.ROM_NOTE_DEG


def _turns_round(motion: Motion, W_alt: np.ndarray, W_best: np.ndarray, body: np.ndarray,
                 scale: float) -> bool:
    """Whether the result ``W_alt`` (F,J,4,4) turns a travelling character's heading off
    the source's by more than ``HEADING_ROUND_DEG``, and farther than ``W_best`` does
    (:func:`usdlattice.solve.path.heading_change`, on the ``body`` joints)."""
    P = motion.positions
    secs = motion.times / float(motion.tcps)

    def turn(W):
        a, _ = heading_change(P, W[:, :, 3, :3], motion.parents, body, motion.up, secs, scale)
        return 0.0 if a is None else a
    a = turn(W_alt)
    return a > K.HEADING_ROUND_DEG and a > turn(W_best)


def _aside(kw) -> bool:
    """Whether the run of ``_deform`` keywords ``kw`` moves the body aside over part of the
    clip: a path detour or a stance stepped aside while obstacles pass."""
    return "detour" in kw or kw.get("stance") == "window"


def _moves(centers, radii, reach) -> bool:
    """Whether any of these spheres ``(F,S,3)``, ``(F,S)`` travels farther than
    ``reach`` (m) over the frames it is present."""
    for s in range(centers.shape[1]):
        c = centers[radii[:, s] > 0, s]
        if len(c) > 1 and float(np.linalg.norm(c.max(0) - c.min(0))) > reach:
            return True
    return False


def _window_profile(contact, secs, amount, speed, accel, fracs=None,
                    shortest=K.DETOUR_MIN_S, near=None):
    """``(F,)`` weights in [0, 1]: 1 on the contact frames and between contacts closer
    than two ramps, faded in before and out after over the ramp that carries ``amount``
    (m) at the performer's pace (:func:`usdlattice.solve.timing.ramp_seconds`, at least
    ``DETOUR_MIN_S``, at most ``RAMP_MAX_S``). ``near``, ``(F,) bool``: the frames the
    body is near the obstacles (within ``IDLE_DISTANCE``); with ``WINDOW_NEAR_GAPS``, a
    gap between contacts whose every frame is near stays stepped aside too."""
    w = np.asarray(contact, bool).astype(float)
    runs = frame_runs(contact)
    T = fade_seconds(float(amount), speed, accel, shortest, fracs=fracs)
    for r in runs:
        for edge, step in ((r[0], -1), (r[-1], 1)):
            fr, b = _ramp(secs, edge, step, T)
            w[fr] = np.maximum(w[fr], b)
    # a gap shorter than two ramps stays stepped aside, and (WINDOW_NEAR_GAPS) one with no
    # frame far from the obstacles
    for r0, r1 in zip(runs[:-1], runs[1:]):
        if secs[r1[0]] - secs[r0[-1]] < 2 * T or (
                WINDOW_NEAR_GAPS and near is not None and np.all(near[r0[-1]:r1[0] + 1])):
            w[r0[-1]:r1[0] + 1] = 1.0
    return w


def _body(res: Deformation) -> np.ndarray:
    """``(J,)`` bool: the result's body joints, or every joint where it has none."""
    return res.in_body if np.any(res.in_body) else np.ones(len(res.in_body), bool)


def _pace_ratios(P, R, secs, floor) -> tuple:
    """The pace of ``R`` (F,J,3) against its source ``P``: its mean joint acceleration,
    fastest joint and largest one-frame acceleration, each over the source's (the
    accelerations' floored at ``floor``, m/s^2)."""
    vs, as_ = peak_kinematics(P, secs)
    vr, ar = peak_kinematics(R, secs)
    return acceleration_ratio(P, R, secs, floor), vr / max(vs, 1e-9), ar / max(as_, floor)


def _deepest(res: Deformation) -> float:
    """The deepest penetration (m) a result leaves."""
    return float(res.pen_after.max()) if res.pen_after.size else 0.0


def _clears_as_much(pen_new: np.ndarray, pen_old: np.ndarray, scale: float) -> bool:
    """Whether the penetration ``pen_new`` is no deeper at its deepest than ``pen_old``,
    but for ``LOCK_PEN_SLACK`` (scaled): the test of a stage kept only where it clears as
    much (the plant lock, the last low-pass)."""
    return (pen_new.max() if pen_new.size else 0.0) <= \
        (pen_old.max() if pen_old.size else 0.0) + K.LOCK_PEN_SLACK * scale


def plausibility_faults(motion: Motion, res: Deformation, obstacles: Obstacles, settings,
                        trunk: bool = False, ratios_out: list | None = None):
    """How far a result is from one a TD would keep: ``(faults, depth)``, the number of
    issue 14's bounds it misses (penetration and foot slide over 1 cm, idle displacement
    over 5 mm, all scaled with the character; mean acceleration over ``ACCEL_RATIO_MAX``;
    with ``SPEED_FAULTS`` the fastest joint and the largest one-frame acceleration over
    ``PEAK_SPEED_RATIO_MAX`` and ``PEAK_ACCEL_RATIO_MAX`` of the source's;
    the hips more than ``HIPS_DROP_FRAC`` of the height below the source's; any frame the
    guard had to take back), then how far it misses them: the sum, over the bounds
    missed, of each measure over its bound (a 13 cm penetration weighs more than a 2 cm
    slide). The measures are the report's (:mod:`usdlattice.solve.measure`). With
    ``trunk`` (an obstacle a path detour applies to), penetration over its
    bound counts ``TRUNK_PEN_FAULTS`` times, and once more where it is over
    ``UNAVOIDED_FRAC`` of the source's deepest (the result does not avoid at all); with ``BIG_SLIDE_FAULTS``, a slide over
    ``BIG_SLIDE_RATIO`` times its bound counts twice. ``ratios_out``, a list, receives each
    measure over its bound (penetration, slide, idle, mean acceleration, then with
    ``SPEED_FAULTS`` the fastest joint and the peak acceleration, then the hips' drop)."""
    P, R = motion.positions, res.world[:, :, 3, :3]
    up = motion.up
    body = _body(res)
    scale = length_scale(P[:, body], up, res.ground)
    secs = motion.times / float(motion.tcps)
    _, plant = foot_plants(P, up, res.ground, secs, res.in_body)
    # a plant turned as a whole is no slide where the path turned it (path.DETOUR_TURN)
    turned = bool(res.detour.get("turn_deg"))
    slide = plant_slide(R - P, plant, P if turned else None, up if turned else None)
    idle = idle_frames(P, res.bones, obstacles, settings.body_radius, scale)
    disp = np.linalg.norm(R - P, axis=-1)[idle][:, body]
    accel, speed, peak = _pace_ratios(P[:, body], R[:, body], secs, K.ACCEL_FLOOR * scale)
    pen = _deepest(res)
    drop, height = _hips_drop(motion, res)
    ratios = [pen / (K.GOOD_PENETRATION * scale),
              (float(slide.max()) if slide.size else 0.0) / (K.GOOD_SLIDE * scale),
              (float(disp.mean()) if disp.size else 0.0) / (K.GOOD_IDLE * scale),
              accel / K.ACCEL_RATIO_MAX]
    if SPEED_FAULTS:
        # the fastest joint and the largest one-frame acceleration, over the source's
        ratios += [speed / K.PEAK_SPEED_RATIO_MAX, peak / K.PEAK_ACCEL_RATIO_MAX]
    hips = drop / max(K.HIPS_DROP_FRAC * height, 1e-12)
    ratios.append(hips)
    if ratios_out is not None:
        ratios_out[:] = ratios
    missed = [r for r in ratios if r > 1.0]
    # folding under an obstacle instead of stepping around it is the fault a TD sees
    # first (issue 14): the hips' drop counts twice
    faults = len(missed) + int(hips > 1.0) * (HIPS_FAULTS - 1) + \
        int(BIG_SLIDE_FAULTS and ratios[1] > K.BIG_SLIDE_RATIO) + \
        int(trunk and ratios[0] > 1.0) * (TRUNK_PEN_FAULTS - 1) + \
        int(trunk and ratios[0] > 1.0 and res.pen_before.size > 0 and
            pen > UNAVOIDED_FRAC * float(res.pen_before.max())) + \
        int(res.guard.get("frames", 0) > 0)
    depth = float(sum(missed))
    if TRUNK_PEN_WEIGHT and trunk and ratios[0] > 1.0:
        # and by as much again in how far the bounds are missed: a detour's fades that
        # move far frames (idle) never lose to walking into what it steps around
        depth += (TRUNK_PEN_FAULTS - 1) * ratios[0]
    return faults, depth


def _deform(motion: Motion, obstacles: Obstacles, settings, anim_to_skel=None, progress=None,
            stance=None, detour=None, hold=None, mean_plants=False,
            brisk_fades=False, brisker=False, target_cap=0.0, drop=False,
            across=False) -> Deformation:
    """One run of the default method; ``stance``: ``None`` (as it stands), ``"check"`` (as
    it stands, recording whether the stance may move) or ``"search"`` (the stance moved by
    :func:`usdlattice.solve.stance.stance_shift`'s offset, when it finds one) or
    ``"window"`` (that offset over the contact only, faded in and out, carried as a
    detour is); ``detour``:
    ``None``, ``"check"`` (recording whether there is a path detour to take) or ``"apply"``
    (the path bent by :func:`usdlattice.solve.path.trunk_detour`); ``hold``: whether the
    hips are held within reach of planted feet (:func:`usdlattice.solve.ik.hip_hold`;
    default ``HIP_HOLD``); ``mean_plants``: on a detour or a stance stepped aside, each
    moved plant starts from its mean push rather than its largest
    (:func:`usdlattice.solve.ik.plant_offsets` ``mean``); ``brisk_fades``: every fade (the
    deformation's, a detour's or dodge's, the plants' blends, the guard's and
    ``keep_plants``') adds up to ``BRISK_SPEED_FRAC`` and ``BRISK_ACCEL_FRAC`` of the
    performer's pace, over at least ``BRISK_DETOUR_MIN_S`` for a detour or a dodge
    (``BRISK_FADES``); ``brisker``: a brisk detour's fades, and with ``brisk_fades``
    every fade, add up to ``BRISKER_ACCEL_FRAC`` of the performer's largest acceleration
    instead (``BRISKER``); ``drop``: the hips held may come down to reach the plants
    (``HOLD_DROP``). Parameters and result as
    :func:`deform_default`'s; ``None`` when ``stance="search"`` or ``"window"`` finds no
    offset.
    """
    tm = {"lattice": 0.0, "constraints": 0.0, "arap": 0.0, "pose": 0.0, "feet": 0.0}
    t0 = t_run = time.perf_counter()
    hold = HIP_HOLD if hold is None else bool(hold)
    # the shares of the performer's pace a fade may add, and a dodge's shortest fade
    pace, pace_min_s = fade_pace(brisk_fades, brisker)
    P = motion.positions
    F = motion.n_frames
    up = motion.up
    rb, mg = settings.body_radius, settings.margin
    bones, nonrigid = rigid_bones(P, motion.parents, motion.world)
    chained, in_body = joint_classes(P, motion.parents, motion.world)
    ground = ground_height(P, in_body, up, settings)
    # every fixed length of the method is given for a REFERENCE_HEIGHT character: gaps are
    # compared in those units (divided by scale), thresholds multiplied by it
    scale = length_scale(P[:, in_body], up, ground)
    centers, radii = sphere_like(obstacles)
    # the skin as the body: capsules that hold each bone's skin find the windows, the
    # skinned points decide the depth (usdlattice.solve.skin)
    skin = None if settings.skin is None else fit_skin(settings.skin, motion.world, bones)
    rj = rb                       # body radius at the joints (anchors, nearness)
    if skin is not None:
        rb, rj = skin.reach[:, None], joint_reach(skin, motion.n_joints)[:, None]

    def penetration(world_, cur_):
        if skin is None:
            return frame_penetration(cur_, bones, obstacles, rb)
        return skin.frame_penetration(world_, obstacles)

    rmax = float(np.max(rb)) if np.size(rb) else 0.0
    pen_before = penetration(motion.world, P)
    animated = animated_mask(motion, anim_to_skel)
    notes = []
    def source_gaps(P_):    # each frame's smallest capsule gap (the windows' own below)
        return min_sphere_gap(P_, bones, centers, radii, rb)

    # source gap to the obstacles; active frames need clearance
    gap = source_gaps(P)
    stance_info = {}
    # with capsules, the stance's contact is these gaps within the margin: where that is
    # no more than STANCE_CONTACT_FRAC of the frames, the stance cannot move
    may_stand = skin is not None or \
        float(np.mean(gap < mg + 1e-9 * scale)) > K.STANCE_CONTACT_FRAC
    if stance is not None and settings.ground_heights is None and may_stand:
        # a standing character that stays in an obstacle: may move as a whole, once
        # (solve/stance.py); with stance="search" the method then works on the moved motion
        W0 = motion.world
        if skin is None:
            def body_depth(s):
                return capsule_penetration(P + s, bones, centers, radii, rb + mg)[0]
        else:   # the skin moved by s is the skin against spheres moved by -s
            def body_depth(s):
                return skin.penetration(W0, centers - s, radii, mg)[0]
        # the skin's candidates: skinned once, only the points within the search's reach
        shifted = None if skin is None else \
            (lambda reach: skin.shifted_depth(W0, centers, radii, mg, reach))
        shift, stance_info = stance_shift(P, bones, motion.parents, in_body, up, body_depth,
                                          scale, search=stance in ("search", "window"),
                                          shifted=shifted)
        stance_info["shift"] = shift
        if stance == "check" and stance_info.get("eligible"):
            # whether the obstacles the body meets move: those it may dodge (STANCE_WINDOW)
            met = stance_info["met"]
            stance_info["moving"] = bool(np.any(met) and _moves(centers[:, met], radii[:, met],
                                                                  rmax))
        if stance == "window":
            # the stance moves for its contact only (a dodge): the offset faded in before
            # the body meets the obstacles and out after, like a detour (below)
            contact_w, window_shift = stance_info.get("contact"), shift
            stance_info["window"] = True
        elif np.any(shift):
            moved = motion.world.copy()
            moved[:, :, 3, :3] += shift
            motion = replace(motion, world=moved)
            P = motion.positions
            gap = source_gaps(P)
            notes.append(f"the whole stance moved by {np.linalg.norm(shift) * 100:.1f} cm, "
                         f"once, for the whole clip: the body is in the obstacles on "
                         f"{stance_info['contact_frac'] * 100:.0f} % of the frames and does not "
                         "travel, and this gave a more plausible result than deforming the "
                         "body (frames far from them move too)")
    if stance in ("search", "window") and not np.any(stance_info.get("shift", 0)):
        return None     # no offset found: nothing to try beyond the result as it stands
    active = gap < mg
    if not np.any(active) or len(bones) == 0:
        lat = body_lattice(P, in_body, up, ground, settings)
        solve = LatticeSolve(lattice=lat, U=lat.vertices(), targets=Targets.empty(),
                             pinned=np.zeros(0, np.int64), frames=np.zeros(F))
        return Deformation(world=motion.world.copy(), Q=P.copy(), bones=bones, nonrigid=nonrigid,
                           chained=chained, in_body=in_body, solves=[solve], pen_before=pen_before,
                           pen_after=penetration(motion.world, P) if stance == "search" else
                           pen_before.copy(), ground=ground, iterations=0, notes=notes,
                           timings=tm, body=skin, stance=stance_info,
                           run_s=time.perf_counter() - t_run)
    secs = motion.times / float(motion.tcps)
    v_src, a_src = frame_kinematics(P[:, in_body] if np.any(in_body) else P, secs)
    # the source's fastest joint (m/s) and largest acceleration (m/s^2): the pace the
    # detour, the re-plants, the guard and keep_plants keep
    v_max, a_max = float(v_src.max()), float(a_src.max())
    carry = np.maximum(mg - gap, 0.0)
    if SKIN_CARRY and skin is not None and centers.shape[1]:
        dsk = skin.penetration(motion.world, centers, radii, mg)[0]
        carry = np.minimum(carry, dsk.reshape(F, -1).max(axis=1))
    w = temporal_weights(active, gap / scale, secs, carry / scale,
                         v_src / scale, a_src / scale, fracs=pace)
    windows = [_Window(fr, P, in_body, settings, up, ground, rj)
               for run in frame_runs(w > 0) for fr in split_where_clear(run, active, gap / scale)]
    # the broad phase per window: each window looks only at the spheres near its frames
    reach = broadphase.reach_for(P, up, rmax, mg)
    near = np.zeros(P.shape[:2])
    for win in windows:
        fr = win.frames
        win.spheres = ids = broadphase.near_in_frames(P[fr], centers[fr], radii[fr], reach)
        jgap = _joint_gap(P[fr], centers[fr][:, ids], radii[fr][:, ids], rj)
        if ANCHOR_GAP >= 0:
            far = (jgap > ANCHOR_GAP * scale) & in_body[None, :]
            win.set_anchors(P[fr][far])
        tb = _along(P[fr], bones, centers[fr][:, ids]) if NEAR_LEVER else None
        gw = sphere_gaps(P[fr], bones, centers[fr][:, ids], radii[fr][:, ids], rb)
        near[fr] = _nearness(jgap / scale, bones, gw / scale, tb)
    tm["lattice"] += time.perf_counter() - t0

    # feet
    feet, plant = foot_plants(P, up, settings.ground_heights or ground, secs, in_body)
    chains = leg_chains(motion.parents, P, feet, animated)
    beta = np.zeros((F, len(chains)))
    plants = np.zeros((F, len(chains)), bool)
    for c, (h, k, a) in enumerate(chains):
        sub = subtree(motion.parents, a)
        plants[:, c] = plant[:, sub].any(axis=1)
        beta[:, c] = _blend_plants(plants[:, c].astype(float), secs)

    hold_w = _hold_weights(P, motion.parents, chains, scale) if chains else None
    hips_j = hips_joint(motion.parents, in_body)
    hips_cap = K.HIPS_CAP_FRAC * body_height(P[:, in_body] if np.any(in_body) else P, up, ground)
    # the clip's own joint limits, enforced smoothly in time after every refit
    limits = Limits(motion.world, motion.skel_world, motion.parents, chained, motion.joints,
                    settings.rom_margin, animated)
    body_pts = np.flatnonzero(in_body)
    world = motion.world.copy()
    Q = P.copy()
    iterations = 0
    max_it = max(int(settings.max_iterations), 1)
    residuals = []
    cur = P
    follow = np.zeros((F, 3))  # whole-body shift toward plants out of reach
    detour_info = {}
    edit_note = None            # the note of a dodge or a detour (notes[edit_note])
    turn = pivot = None         # the detour's turn of the body (F,3,3) about the pelvis
    if stance == "window":
        aside = float(np.linalg.norm(window_shift))
        prof = _window_profile(contact_w, secs, aside, v_max, a_max, fracs=pace,
                               shortest=pace_min_s, near=gap < K.IDLE_DISTANCE * scale)
        follow = prof[:, None] * window_shift
        # the step's course within the clip: aside already at its start, or still at its end
        when = {(False, False): "while the moving obstacles pass, and back",
                (False, True): "while the moving obstacles are at it, and stays aside to the "
                               "end of the clip",
                (True, False): "from the start of the clip until the moving obstacles have "
                               "passed",
                (True, True): "for as long as the moving obstacles are at it",
                }[bool(prof[0] > 1e-3), bool(prof[-1] > 1e-3)]
        detour = "apply"    # from here on carried as a detour is (plants, keep_plants)
        detour_info = {"eligible": True, "shift_m": aside, "window": True}
        edit_note = len(notes)
        notes.append(f"the whole stance steps aside by {aside * 100:.1f}"
                     f" cm {when}: the body is in them on "
                     f"{stance_info['contact_frac'] * 100:.0f} % of the frames and does not "
                     "travel, and this gave a more plausible result than deforming the body "
                     "or moving the stance for the whole clip (the step fades in before they "
                     "meet the body and out after)")
    elif detour is not None:
        # an obstacle at the trunk or in the legs' way of a travelling character: step
        # around it (solve/path.py); "check" only records whether there is a detour to take
        follow, _ = trunk_detour(P, motion.parents, in_body, up, centers, radii, rj, mg, secs,
                                 scale, v_max, a_max,
                                 brisk=detour == "brisk" or (brisk_fades and detour == "apply"),
                                 brisker=brisker, near=gap < K.IDLE_DISTANCE * scale)
        if detour == "brisk":
            detour = "apply"    # from here on a detour like any other
        detour_info = {"eligible": bool(np.any(follow)),
                       "shift_m": float(np.linalg.norm(follow, axis=-1).max())}
        if detour != "apply":
            follow = np.zeros((F, 3))
        elif np.any(follow):
            if solve_path.DETOUR_TURN:
                # the body turns with the path, about the pelvis (solve/path.py)
                ang = detour_turn(P, motion.parents, in_body, up, follow, secs)
                if np.any(ang):
                    turn = turn_matrices(ang, up)
                    pivot = P[:, hips_j].copy()
                    detour_info["turn_deg"] = float(np.degrees(np.abs(ang).max()))
            turn_note = "," if turn is None else \
                f", turning by up to {detour_info['turn_deg']:.0f} degrees,"
            edit_note = len(notes)
            notes.append(f"the path bends around the obstacles on it by up to "
                         f"{detour_info['shift_m'] * 100:.1f} cm{turn_note} and this gave a more "
                         "plausible result than deforming the body (the detour starts and "
                         "ends farther from them)")
    if np.any(follow):      # the whole body moved by the dodge or the detour (turned first)
        world = motion.world.copy()
        if turn is not None:
            world = _turn_world(world, turn, pivot)
        world[:, :, 3, :3] += follow[:, None, :]
        cur = world[:, :, 3, :3]
    held = np.zeros(F)          # how far the joint limits hold each frame back (m)
    held_hips = np.zeros(F)     # how far the hips were held within their plants' reach (m)
    push_cap = float(radii.max()) + rmax + mg if radii.size else rmax + mg
    # workers fork here, each with a copy of the windows (see usdlattice.methods.workers)
    last_ik = None
    spin = None         # the plants' turn with a turned detour (set by the leg IK stage)
    turn_mv = None      # what the detour's turn moves the ankles by (CARRY_EXCESS)
    pool = WindowPool(windows, settings.jobs)
    best = None     # (deficit, iteration, world, Q, last_ik, held, held_hips) (KEEP_BEST)
    # plants whose offsets a foot could not carry across the gap between them (PLANT_JUMP)
    jump = {"secs": secs, "jump_speed": v_max} if PLANT_JUMP else {}
    # the obstacles' velocities, where one moves: across them, the way out of one (SWEEP_PUSH)
    cvel = np.gradient(centers, secs, axis=0) if F > 1 and centers.shape[1] else None
    sweeps = cvel is not None and bool(np.any(np.linalg.norm(cvel, axis=-1) >
                                              K.SWEEP_SPEED * scale))
    sweep = (cvel, np.gradient(P, secs, axis=0)) if across and sweeps else None
    with pool:
        for it in range(max_it + 1):
            t0 = time.perf_counter()
            # per window, its frames against its near spheres; depth includes the margin
            per_window, deficit, clear = [], 0.0, True
            for win in windows:
                fr, ids = win.frames, win.spheres
                if skin is None:
                    dw = capsule_penetration(cur[fr], bones, centers[fr][:, ids],
                                             radii[fr][:, ids], rb + mg)
                else:  # the skinned points decide the depth
                    dw = skin.penetration(world[fr], centers[fr][:, ids], radii[fr][:, ids], mg)
                per_window.append(dw)
                if it == 0 and target_cap > 0 and dw[0].size:
                    # no target moves farther than this many times the window's deepest
                    # source penetration (margin included): beyond, what the hips' hold
                    # or the limits keep taking back only winds the targets up
                    win.cap = target_cap * float(dw[0].max())
                if dw[0].size:
                    deficit = max(deficit, float(dw[0].max()))
                    clear = clear and float(dw[0].max()) - mg <= 0.0
            if skin is not None:
                tm["skin"] = skin.seconds
            residuals.append(deficit)
            if KEEP_BEST and it > 0:
                # the iteration that left the least is the result, if a later one is worse
                if best is None or deficit < best[0] - K.TARGET_MIN_DEPTH * scale:
                    best = (deficit, it, world, Q, last_ik, held, held_hips)
            if it > 0 and clear:
                tm["constraints"] += time.perf_counter() - t0
                break
            if it == max_it:
                tm["constraints"] += time.perf_counter() - t0
                break
            iterations = it + 1
            any_change = False
            for win, (sub_depth, sparam) in zip(windows, per_window):
                win.begin()
                fr = win.frames
                ff, bb, ss = np.nonzero(sub_depth > K.TARGET_MIN_DEPTH * scale)
                for f_local, b, s in zip(ff, bb, ss):
                    f = fr[f_local]
                    if w[f] < 1.0 - 1e-9:
                        continue
                    a_j, b_j = bones[b]
                    A, B = cur[f, a_j], cur[f, b_j]
                    par = sparam[f_local, b, s]
                    x = A + par * (B - A)
                    c = centers[f, win.spheres[s]]
                    n = x - c
                    nn = np.linalg.norm(n)
                    if nn < 1e-9:
                        n = np.eye(3)[up]
                    else:
                        n = n / nn
                    amount = sub_depth[f_local, b, s]
                    if sweep is not None:
                        cvel, jvel = sweep
                        n, amount = _sweep_push(
                            x - c, nn, amount, n, cvel[f, win.spheres[s]],
                            jvel[f, a_j] + par * (jvel[f, b_j] - jvel[f, a_j]),
                            K.SWEEP_SPEED * scale)
                    delta = (GAIN if it > 0 else 1.0) * amount * n
                    if turn is not None:    # the lattice is the source's: turn it back
                        delta = turn[f].T @ delta
                    # rest-space points whose cells are moved: the closest point and the bone's joints
                    As, Bs = P[f, a_j], P[f, b_j]
                    xs = As + par * (Bs - As)
                    pts = np.stack([xs, As, Bs])
                    corners, _ = win.lat.locate(pts)
                    win.add(np.unique(corners.ravel()), delta, reuse=it > 0 and REUSE)
                if win.commit():
                    win.iterations += 1
                    any_change = True
            tm["constraints"] += time.perf_counter() - t0
            if not any_change and not (it == 0 and np.any(follow)):
                break
            t0 = time.perf_counter()
            pool.solve([k for k, win in enumerate(windows) if win.dirty])
            tm["arap"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            disp = np.zeros_like(P)
            for win in windows:
                fr = win.frames
                D = deform_points(win.lat, win.U, P[fr][:, body_pts])
                wj = w[fr][:, None] * near[fr][:, body_pts]
                disp[fr[:, None], body_pts[None, :]] = wj[:, :, None] * (D - P[fr][:, body_pts])
            Q = P + smooth_in_time(disp, secs)
            # the frames whose pose the deformation bends; elsewhere Q is the source turned
            # and moved as a whole, whose local rotations the limits leave as they are
            bent = np.any(Q != P, axis=(1, 2))
            if turn is not None:
                Q[:, body_pts] = _turn_points(Q[:, body_pts], turn, pivot)
            if np.any(follow):
                Q[:, body_pts] += follow[:, None, :]
            if HIPS_CAP and in_body[hips_j]:
                # the hips stay within HIPS_CAP_FRAC of the height of their source
                # height: the body above them bends down instead of the legs folding
                over = np.maximum(P[:, hips_j, up] - Q[:, hips_j, up] - hips_cap, 0.0)
                if np.any(over):
                    over = smooth_in_time(over[:, None, None] * np.eye(3)[up], secs)
                    Q[:, hips_j] += np.maximum(over[:, 0], 0.0)
                    bent |= np.any(over[:, 0] > 0.0, axis=1)
            world = refit(motion.world, Q, motion.parents, chained, animated)
            refit_world = world
            if LIMITS:
                world = _limit(limits, world, bent, secs)
            # how far the limits hold each frame's body back from the refit pose (m)
            held = np.linalg.norm(world[:, body_pts, 3, :3] - refit_world[:, body_pts, 3, :3],
                                  axis=-1).max(axis=1) if body_pts.size else np.zeros(F)
            tm["pose"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            if chains:
                short = np.zeros((F, len(chains), 3))

                def offsets_for(world_, push_):
                    # the plants' offsets, and what each pushed plant lacks (into short)
                    short[:] = 0.0
                    return plant_offsets(world_, motion.world, push_, chains, plants, up, beta,
                                         short, cap=push_cap,
                                         min_shift=K.PLANT_SHIFT_MIN * scale,
                                         minimax=PLANT_MINIMAX and detour == "apply",
                                         mean=mean_plants and detour == "apply",
                                         drop=K.HOLD_DROP_FRAC if drop else 0.0, **jump)

                push0, spin, sweep = Q - P, None, None
                if turn is not None:    # each plant turns and moves with the path as a whole
                    push0, spin, sweep = _plant_turn(push0, P, chains, plants, beta, turn,
                                                     pivot, follow)

                def turned(o):          # a moved plant also turns about its middle frame
                    return o if sweep is None else o + np.where(
                        np.any(o != 0, axis=2, keepdims=True), sweep, 0.0)

                offs = turned(offsets_for(world, push0))
                if hold:
                    # hips carried out of their planted legs' reach come back (the body
                    # above them bends instead): refit once more, and the plants again
                    dh = hip_hold(world, motion.world, chains, beta, up, offs,
                                  drop=K.HOLD_DROP_FRAC if drop else 0.0)
                    if np.abs(dh).max() > K.HOLD_MIN * scale:
                        dh = smooth_in_time(dh[:, None, :], secs)[:, 0, :]
                        nh = np.linalg.norm(dh, axis=-1)
                        held_hips = np.maximum(held_hips, nh)
                        push = push0        # the plants take the obstacles' push alone
                        # only the held frames are refit (and limited, with the limits'
                        # low-pass reach around them)
                        fh = nh > 0.0   # the low-pass is exactly zero beyond 3 sigma
                        Q = Q + hold_w[None, :, None] * dh[:, None, :]
                        world = world.copy()
                        world[fh] = refit(motion.world[fh], Q[fh], motion.parents, chained,
                                          animated)
                        if LIMITS:
                            world = _limit(limits, world, fh, secs)
                        offs = turned(offsets_for(world, push))
                # the hips follow a plant that their legs cannot reach: next
                # iteration, the body moves by part of what the plant lacks
                s = short.sum(axis=1)
                if np.any(s):
                    follow += FOLLOW_GAIN * smooth_in_time(s[:, None, :], secs)[:, 0, :]
                    if CAP_FOLLOW:      # no farther than it takes to leave an obstacle
                        n = np.linalg.norm(follow, axis=-1, keepdims=True)
                        follow *= np.minimum(1.0, push_cap / np.maximum(n, 1e-12))
                # frames the deformation leaves alone keep their feet, unless their
                # plant moves as a whole
                moved = np.any(Q != P, axis=(1, 2))[:, None] | np.any(offs != 0, axis=2)
                carry = None
                if SWING_CARRY:
                    exc = offs
                    if CARRY_EXCESS and np.any(follow):
                        # the whole body's move (the path's detour and turn, the hips
                        # following their plants) is the swing foot's already: only the
                        # rest of each moved plant's offset is carried
                        if turn_mv is None:     # the turn's share: the same each iteration
                            Pa = P[:, [a for (_, _, a) in chains]]
                            turn_mv = (Pa if turn is None else _turn_points(Pa, turn, pivot)) - Pa
                        mv = turn_mv + follow[:, None, :]
                        mv[..., up] = 0.0
                        exc = np.where(np.any(offs != 0, axis=2, keepdims=True), offs - mv, 0.0)
                    carry = swing_offsets(exc, plants, secs, fade=lambda d: fade_seconds(
                        d, v_max, a_max, PLANT_BLEND_S, fracs=pace))
                world = foot_ik(world, motion.world, motion.parents, chains, beta * moved, offs,
                                carry=carry, spin=spin)
                last_ik = (beta * moved, offs)  # the swing feet carry theirs already
            tm["feet"] += time.perf_counter() - t0
            if DEPOP and DEPOP_IN_LOOP:
                # the next iteration measures (and pushes) the pose without its pops
                t0 = time.perf_counter()
                world, _ = smooth_pops(motion.world, world, secs, motion.parents,
                                       motion.skel_world, in_body, a_floor=K.ACCEL_FLOOR * scale)
                if chains and DEPOP_IK:
                    world = foot_ik(world, motion.world, motion.parents, chains, *last_ik,
                                    spin=spin)
                tm["depop"] = tm.get("depop", 0.0) + time.perf_counter() - t0
            cur = world[:, :, 3, :3]
            if progress is not None:
                progress("iterations", it + 1, max_it)

    if best is not None and residuals[-1] > best[0] + K.TARGET_MIN_DEPTH * scale:
        _, _, world, Q, last_ik, held, held_hips = best
        cur = world[:, :, 3, :3]
    if DEPOP and iterations:
        t0 = time.perf_counter()
        world, depopped = smooth_pops(motion.world, world, secs, motion.parents,
                                      motion.skel_world, in_body, a_floor=K.ACCEL_FLOOR * scale)
        relimit = False
        if LIMITS and DEPOP_LIMIT:
            # the low-passes of pops blend rotations that were each within the limits into
            # ones that need not be: the limits once more, smoothly, where the pose moved
            lim_w = _limit(limits, world, np.any(world != motion.world, axis=(2, 3)), secs)
            relimit = not np.array_equal(lim_w, world)
            world = lim_w
        if (depopped or relimit) and chains and last_ik is not None:
            # the plants go back where the IK put them (the low-pass must not slide them),
            # blended in and out over as long as what the low-pass moved them needs
            world = _replant(world, motion, chains, last_ik, secs, v_max, a_max, spin, pace)
        cur = world[:, :, 3, :3]
        tm["depop"] = tm.get("depop", 0.0) + time.perf_counter() - t0
    if SETTLE and iterations:
        t0 = time.perf_counter()
        settled = _settled(world, motion, limits, chains, plants, spin, secs)
        # kept where it clears as much (low-passed, a push that just cleared can fall
        # short again: the shared spinning kick's, by 2.6 cm) and does not turn a walk
        # round (seed 21's CMU walk with a sweep at its hand from its first frame, every
        # bound met low-passed, its pelvis going backwards: heading 175 degrees off)
        pen0, pen1 = penetration(world, cur), penetration(settled, settled[:, :, 3, :3])
        if _clears_as_much(pen1, pen0, scale) and \
                not _turns_round(motion, settled, world, in_body, scale):
            world = settled
            cur = world[:, :, 3, :3]
        tm["depop"] = tm.get("depop", 0.0) + time.perf_counter() - t0
    held_by = None
    if GUARD and iterations:
        # plausibility before clearance: no broken pose is the output (solve/guard.py)
        t0 = time.perf_counter()
        world, held_by = guard(motion.world, world, secs, motion.parents, motion.skel_world,
                               limits, in_body, speed=v_max,
                               accel=a_max, a_floor=K.ACCEL_FLOOR * scale,
                               plants=(chains, plants) if chains else None, fracs=pace)
        if REGUARD and held_by.frames.any() and chains and last_ik is not None:
            # the plants the guard moved the feet off: the leg IK once more, and the guard
            # on what that IK changes (toward the guarded pose)
            ik_world = _replant(world, motion, chains, last_ik, secs, v_max, a_max, spin, pace)
            world, held2 = guard(motion.world, ik_world, secs, motion.parents,
                                 motion.skel_world, limits, in_body, speed=v_max,
                                 accel=a_max, a_floor=K.ACCEL_FLOOR * scale,
                                 base=world, plants=(chains, plants), fracs=pace)
            held_by.frames |= held2.frames
            held_by.rom = max(held_by.rom, held2.rom)   # the IK's own, taken back
            for j, n in held2.joints.items():
                held_by.joints[j] = max(held_by.joints.get(j, 0), n)
            held_by.left = held2.left if held2.left else held_by.left
        cur = world[:, :, 3, :3]
        tm["guard"] = time.perf_counter() - t0
    detoured = detour == "apply" and bool(detour_info.get("eligible"))
    if KEEP_PLANTS and iterations and chains:
        # a planted foot that still slides beyond GUARD_SLIDE: the pose goes back toward
        # the source there (solve/guard.py keep_plants). On a path detour, going back
        # toward the source takes back the path's own edit and walks into what it steps
        # around (a ball on the Blender walk's path: 22.9 cm left instead of a 3.2 cm
        # slide): there only slides beyond DETOUR_SLIDE_FACTOR times that go back.
        t0 = time.perf_counter()
        world, slid = keep_plants(motion.world, world, secs, motion.parents, motion.skel_world,
                                  plant, slide=K.GOOD_SLIDE * scale,
                                  broken=K.GUARD_SLIDE * scale *
                                  (DETOUR_SLIDE_FACTOR if detoured else 1.0),
                                  speed=v_max, accel=a_max, body=in_body,
                                  a_floor=K.ACCEL_FLOOR * scale,
                                  up=None if turn is None else up, fracs=pace)
        if slid.any():
            if held_by is None:
                held_by = Held(frames=np.zeros(F, bool))
            held_by.frames = held_by.frames | slid
            held_by.slide = int(slid.sum())
            cur = world[:, :, 3, :3]
        tm["guard"] = tm.get("guard", 0.0) + time.perf_counter() - t0
    plants_locked = 0
    pen_after = None            # measured by the lock where it runs
    if LOCK_PLANTS and iterations and chains and turn is None:
        # a planted foot that still drifts beyond its bound: held in place by the leg IK,
        # guarded as the re-plants are; kept where it slides less and clears as much
        t0 = time.perf_counter()
        locked, n_locked = _lock_plants(world, motion, chains, plants, plant, secs, v_max,
                                        a_max, K.GOOD_SLIDE * scale, pace)
        if n_locked:
            locked, _ = guard(motion.world, locked, secs, motion.parents,
                              motion.skel_world, limits, in_body, speed=v_max,
                              accel=a_max, a_floor=K.ACCEL_FLOOR * scale, base=world,
                              plants=(chains, plants), fracs=pace)
            L = locked[:, :, 3, :3]
            before_s, after_s = plant_slide(cur - P, plant), plant_slide(L - P, plant)
            pen_after, pen1 = penetration(world, cur), penetration(locked, L)
            if after_s.max() < before_s.max() and _clears_as_much(pen1, pen_after, scale) \
                    and not _paced_worse(P[:, in_body], cur[:, in_body], L[:, in_body], secs,
                                         K.ACCEL_FLOOR * scale):
                world, cur, pen_after = locked, L, pen1
                plants_locked = n_locked
        tm["guard"] = tm.get("guard", 0.0) + time.perf_counter() - t0
    if edit_note is not None and np.any(follow) and iterations:
        # the note says what the result does: a dodge or a detour that the guard or
        # keep_plants took back (most of it) is said as such, with what is left of it
        planned = float(detour_info.get("shift_m", 0.0))
        left = float(np.linalg.norm(whole_body_shift(cur - motion.positions, in_body, up),
                                    axis=-1).max())
        if left < EDIT_KEPT_FRAC * planned:
            what = "the stance was to step aside" if detour_info.get("window") else \
                "the path was to bend around the obstacles on it"
            notes[edit_note] = (f"{what} by up to {planned * 100:.1f} cm, but keeping the "
                                f"motion plausible took most of it back: the body moves "
                                f"aside by at most {left * 100:.1f} cm in the result")
    if pen_after is None:
        pen_after = penetration(world, cur)
    if chains and iterations:
        notes += _moved_plant_notes(cur - P, follow, chains, plants, motion,
                                    idle_frames(P, bones, obstacles, settings.body_radius,
                                                scale), K.PLANT_MOVE_NOTE * scale)
    if skin is not None:
        tm["skin"] = skin.seconds
    guard_rep = {}
    if held_by is not None:
        guard_rep = {"frames": int(held_by.frames.sum()), "hinge_frames": held_by.hinge,
                     "twist_frames": held_by.twist, "pop_frames": held_by.pop,
                     "rom_frames": held_by.rom,
                     "slide_frames": held_by.slide,
                     "joints": {motion.joints[j].split("/")[-1]: n
                                for j, n in sorted(held_by.joints.items())},
                     "left": dict(held_by.left)}
    if plants_locked:
        guard_rep["plants_locked"] = plants_locked
    deep = pen_after.max(axis=1) > mg if pen_after.size else np.zeros(F, bool)
    if held_by is not None and np.any(deep & held_by.frames):
        f = int(np.argmax(np.where(held_by.frames, pen_after.max(axis=1), -1.0)))
        why = [w for w, n in (("bend a knee or elbow the wrong way", held_by.hinge),
                              (f"twist a joint by more than {K.TWIST_LIMIT_DEG:g} degrees",
                               held_by.twist),
                              ("pop (move a joint faster than the performer)", held_by.pop),
                              (f"take a joint beyond the clip's range of motion (+"
                               f"{settings.rom_margin:g} degrees)", held_by.rom),
                              ("slide a planted foot", held_by.slide)) if n]
        notes.append(f"plausibility before clearance: {pen_after.max() * 100:.1f} cm of "
                     f"penetration remains (deepest where the motion was kept plausible: "
                     f"{pen_after[f].max() * 100:.1f} cm at time {motion.times[f]:g}; "
                     f"{int(np.sum(deep))} frames deeper than the margin) because clearing it "
                     f"would {' or '.join(why)}: {int(held_by.frames.sum())} frames were "
                     "scaled back toward the source")
    elif pen_after.size and pen_after.max() > mg and held_back(pen_after, held, mg):
        f = int(np.argmax(pen_after.max(axis=1)))
        notes.append(f"plausibility before clearance: {pen_after.max() * 100:.1f} cm of penetration "
                     f"remains (deepest at time {motion.times[f]:g}; "
                     f"{int(np.sum(pen_after.max(axis=1) > mg))} frames deeper than the margin) "
                     "because clearing it would bend a knee or elbow the wrong way, twist a limb "
                     f"by more than {K.TWIST_LIMIT_DEG:g} degrees or leave the clip's range of "
                     f"motion (+{settings.rom_margin:g} degrees): the joint limits hold the body "
                     f"back by up to {held.max() * 100:.1f} cm there, and the motion is kept "
                     "plausible")
    else:
        notes += window_notes(pen_after, windows, motion.times, mg, iterations)
    hold_on = held_hips > K.GOOD_SLIDE * scale
    hold_rep = {"frames": int(hold_on.sum()), "max_m": float(held_hips.max())}
    if np.any(deep & hold_on):
        f = int(np.argmax(np.where(hold_on, pen_after.max(axis=1), -1.0)))
        notes.append(f"plausibility before clearance: the hips were held within reach of "
                     f"the planted feet on {hold_rep['frames']} frames (by up to "
                     f"{held_hips.max() * 100:.1f} cm) so that no planted foot slides; "
                     f"{pen_after[f].max() * 100:.1f} cm of penetration is left where that "
                     f"held the body back (time {motion.times[f]:g})")
    rom = {}
    if iterations:
        ex = _rom_excess(limits, world, motion)
        if ex.size:
            worst = int(np.argmax(ex.max(axis=0)))
            rom = {"deg": float(ex.max()), "hip": worst in {h for h, _, _ in chains}}
        note = _rom_note(ex, motion, chains, settings.rom_margin)
        if note:
            notes.append(note)
    solves = []
    for win in windows:
        wt = np.zeros(F)
        wt[win.frames] = w[win.frames]
        if win.disp:
            tg = Targets(index=win.idx, position=win.tgt, frame=np.zeros(len(win.idx), np.int64))
            pinned = win.pinned
        else:
            tg, pinned = Targets.empty(), pinned_vertices(win.lat, settings)
        solves.append(LatticeSolve(lattice=win.lat, U=win.U, targets=tg, pinned=pinned, frames=wt))
    factorisations = int(sum(win.factorisations for win in windows))
    solves_n = int(sum(win.solves for win in windows))
    updates = int(sum(win.updates for win in windows))
    return Deformation(world=world, Q=Q, bones=bones, nonrigid=nonrigid, chained=chained,
                       in_body=in_body, solves=solves, pen_before=pen_before, pen_after=pen_after,
                       ground=ground, iterations=iterations, notes=notes, timings=tm,
                       residuals=residuals, factorisations=factorisations, arap_solves=solves_n,
                       jobs=pool.jobs, body=skin, window_iterations=[int(w.iterations) for w in windows],
                       low_rank_updates=updates, guard=guard_rep, stance=stance_info,
                       detour=detour_info, hold=hold_rep if hold else {},
                       rom=rom, sweeps=sweeps, run_s=time.perf_counter() - t_run)


def _rom_excess(limits, world, motion) -> np.ndarray:
    """Each limited joint's excess over the clip's own widened range of motion, degrees,
    ``(F,J)`` (:meth:`usdlattice.solve.limits.Limits.rom_excess`; 0 on other joints)."""
    _, R = local_rotations(world, motion.skel_world, motion.parents)
    ex = np.degrees(limits.rom_excess(matrix_to_quat(R)))
    ex[:, ~limits.limited] = 0.0
    return ex


def _rom_note(ex, motion, chains, margin) -> str | None:
    """The note of a result whose joints leave the clip's own range of motion widened by
    ``margin`` (degrees), ``ex`` (:func:`_rom_excess`), by more than ``ROM_NOTE_DEG``: the
    joints (up to three, worst first), by how much, when, and what holds them there;
    ``None`` within it."""
    worst = ex.max(axis=0) if ex.size else np.zeros(0)
    js = [int(j) for j in np.argsort(-worst, kind="stable") if worst[j] > K.ROM_NOTE_DEG][:3]
    if not js:
        return None
    legs = set()
    for (h, k, a) in chains:
        legs |= {h, k} | set(int(x) for x in subtree(motion.parents, a))
    over = ex > K.ROM_NOTE_DEG
    f = int(np.argmax(ex[:, js[0]]))
    names = ", ".join(f"{motion.joints[j].split('/')[-1]} by {worst[j]:.1f}" for j in js)
    why = ("the leg IK holds the planted feet under a body that moved"
           if any(j in legs for j in js) else
           "the stages after the joint limits (the feet put back on their plants, the "
           "guard) moved them")
    n = int(over.any(axis=1).sum())
    return (f"the range of motion is left: {names} degrees beyond the clip's own widened by "
            f"{margin:g} degrees (worst at time {motion.times[f]:g}; "
            f"{n} frame{'s' if n != 1 else ''} over {K.ROM_NOTE_DEG:g} degree), where {why}")


def _moved_plant_notes(dvec, follow, chains, plants, motion, idle, least):
    """One note per foot plant that the result moves as a whole, by more than ``least``
    (m) beyond the body's own move in the ground plane (``follow``: a dodge's or a
    detour's, which their notes say), over frames far from every obstacle (``idle``):
    a foot that stands elsewhere for the whole plant, frames the obstacles do not reach
    moved with it.

    Parameters
    ----------
    dvec : (F,J,3) float
        The result's joint displacements from the source.
    follow : (F,3) float
    chains : list of (hip, knee, ankle)
    plants : (F,C) bool
    motion : Motion
    idle : (F,) bool
    least : float

    Returns
    -------
    list of str
    """
    notes = []
    for c, (_, _, a) in enumerate(chains):
        for run in frame_runs(plants[:, c]):
            far = run[idle[run]]
            if far.size == 0:
                continue
            move = float(np.linalg.norm(dvec[far, a] - follow[far], axis=-1).mean())
            if move > least:
                t = motion.times
                notes.append(f"the {motion.joints[a].split('/')[-1]} plant from time "
                             f"{t[run[0]]:g} to {t[run[-1]]:g} moves by {move * 100:.1f} cm as "
                             f"a whole, out of the obstacles' way: {far.size} "
                             f"frame{'s' if far.size != 1 else ''} far from them "
                             f"move{'s' if far.size == 1 else ''} with it")
    return notes


def window_notes(pen_after, windows, times, margin, iterations):
    """One best-effort note per time window that is still deeper than ``margin``.

    Parameters
    ----------
    pen_after : (F,S) float
        Deepest penetration per frame and obstacle of the result.
    windows : list of _Window
    times : (F,) float
        Time codes.
    margin : float
    iterations : int
        Iterations of the whole run (for penetration outside every window).

    Returns
    -------
    list of str
    """
    notes = []
    if not pen_after.size:
        return notes
    deep = pen_after.max(axis=1)
    seen = np.zeros(len(deep), bool)
    many = len(windows) > 1
    for k, win in enumerate(windows):
        fr = win.frames
        seen[fr] = True
        if deep[fr].max() <= margin:
            continue
        f = int(fr[np.argmax(deep[fr])])
        where = (f"in window {k} (times {times[fr[0]]:g}-{times[fr[-1]]:g}) " if many else "")
        notes.append(f"best effort: {deep[f] * 100:.1f} cm of penetration remains {where}(deepest "
                     f"at time {times[f]:g}) after {win.iterations} iterations; the body may stay "
                     "in the obstacle for much of the clip, or a leg be unable to reach where its "
                     "plant must go (a larger --max-iterations may help)")
    rest = np.where(seen, 0.0, deep)
    if rest.max() > margin:
        f = int(np.argmax(rest))
        notes.append(f"best effort: {rest[f] * 100:.1f} cm of penetration remains outside the "
                     f"deformed windows (deepest at time {times[f]:g}) after {iterations} "
                     "iterations")
    return notes


def held_back(pen: np.ndarray, held: np.ndarray, margin: float) -> bool:
    """Whether the joint limits are why penetration remains: on the frames still deeper
    than ``margin``, the limits held the body back (``held``, m) by more than the missing
    clearance's remainder would need (at least the margin).

    Parameters
    ----------
    pen : (F,S) float
        Remaining penetration per frame and obstacle (m).
    held : (F,) float
        Largest joint displacement the limits caused per frame (m).
    margin : float
    """
    deep = pen.max(axis=1) > margin
    return bool(np.any(deep) and np.max(held[deep]) > max(margin, 1e-9))


def _limit(limits, world, moved, secs):
    """The clip's joint limits enforced smoothly in time
    (:meth:`usdlattice.solve.limits.Limits.smooth_apply`) on the frames the deformation
    moved and those within the smoothing's reach of them; other frames are untouched."""
    fm = np.any(moved, axis=tuple(range(1, moved.ndim)))
    if not fm.any():
        return world
    dt = float(np.median(np.diff(secs))) if len(secs) > 1 else 1.0
    reach = int(np.ceil(3.0 * K.LIMIT_SMOOTH_S / max(dt, 1e-9))) + 1
    idx = np.flatnonzero(fm)
    sel = np.zeros(len(fm), bool)
    for s, e in zip(idx[np.r_[True, np.diff(idx) > 1]], idx[np.r_[np.diff(idx) > 1, True]]):
        sel[max(s - reach, 0):e + reach + 1] = True
    out = world.copy()
    # each stretch of touched frames on its own: the low-pass must not run across a gap
    for fr in frame_runs(sel):
        out[fr] = limits.take(fr).smooth_apply(world[fr], secs[fr])
    return out


def _replant(world, motion, chains, last_ik, secs, speed, accel, spin=None, fracs=None):
    """The leg IK once more on the plants of the last iteration, each plant's blend as
    long as carrying the foot's distance from its plant needs at the performer's pace
    (:func:`usdlattice.solve.timing.ramp_seconds`; at least ``PLANT_BLEND_S``)."""
    beta, offs = last_ik
    beta2, offs2 = beta.copy(), offs.copy()
    for c, (h, k, a) in enumerate(chains):
        full = beta[:, c] >= 1.0 - 1e-9
        if not full.any():
            continue
        goal = motion.world[:, a, 3, :3] + offs[:, c]
        dev = np.linalg.norm(world[:, a, 3, :3] - goal, axis=-1)
        for run in frame_runs(full):
            T = fade_seconds(float(dev[run].max()), speed, accel, PLANT_BLEND_S, fracs=fracs)
            for edge, step in ((run[0], -1), (run[-1], 1)):
                fr, b = _ramp(secs, edge, step, T)
                up = b > beta2[fr, c]
                beta2[fr[up], c] = b[up]
                offs2[fr[up], c] = offs[edge, c]
    if not REPLANT_CARRY:
        return foot_ik(world, motion.world, motion.parents, chains, beta2, offs2, spin=spin)
    # the ankle: exactly on its plant on planted frames; between plants, where the pose put
    # it plus the plant errors at both ends, carried across the whole swing (a smoothstep),
    # so the foot does not jump to its plant over a short blend. The foot's orientation
    # blends back over the ramps above.
    full = beta >= 1.0 - 1e-9
    carry = np.zeros_like(offs)
    for c, (h, k, a) in enumerate(chains):
        idx = np.flatnonzero(full[:, c])
        if idx.size == 0:
            continue
        err = motion.world[:, a, 3, :3] + offs[:, c] - world[:, a, 3, :3]
        starts = idx[np.r_[True, np.diff(idx) > 1]]
        ends = idx[np.r_[np.diff(idx) > 1, True]]
        gaps = secs[starts[1:]] - secs[ends[:-1]]
        fade = float(np.median(gaps)) if gaps.size else K.RAMP_MAX_S
        for s_, e_ in zip(starts[1:], ends[:-1]):
            fr = np.arange(e_ + 1, s_)
            u = _smoothstep((secs[fr] - secs[e_]) / max(secs[s_] - secs[e_], 1e-12))
            carry[fr, c] = (1 - u)[:, None] * err[e_] + u[:, None] * err[s_]
        for edge, step in ((starts[0], -1), (ends[-1], 1)):
            fr, b = _ramp(secs, edge, step, fade)
            carry[fr, c] = b[:, None] * err[edge]
    return foot_ik(world, motion.world, motion.parents, chains, full.astype(float), offs,
                   carry=carry, turn=beta2, spin=spin)


def _settled(world, motion, limits, chains, plants, spin, secs):
    """``world`` low-passed (:func:`usdlattice.solve.depop.settle`), within the limits once
    more where it moved (``SETTLE_LIMIT``), its planted ankles back where they were
    (:func:`_keep_ankles`); a frame ``world`` left as the source had it stays so."""
    settled = settle(motion.world, world, motion.parents, motion.skel_world)
    if LIMITS and SETTLE_LIMIT:
        # the low-pass blends rotations each within the limits into ones that need not
        # be: the limits once more, where the pose moved (as after the pops' low-pass)
        settled = _limit(limits, settled, np.any(settled != motion.world, axis=(2, 3)), secs)
    if chains:
        # the hips' and the legs' changes, each low-passed, need not keep a planted foot
        # where the leg IK held it under moved hips: the planted ankles go back where they
        # were, by the leg IK, blended out over the low-pass's reach
        settled = _keep_ankles(settled, world, motion, chains, plants, spin)
    # a frame the result left as it was (SETTLE_EPS) stays so, bit for bit
    same = np.abs(world - motion.world).max(axis=(1, 2, 3)) <= K.SETTLE_EPS
    settled[same] = world[same]
    return settled


def _keep_ankles(world, before, motion, chains, plants, spin=None):
    """``world`` with each planted ankle back where ``before`` had it, by the leg IK
    (:func:`usdlattice.solve.ik.foot_ik`): fully on the planted frames, blended out by a
    smoothstep over the ``SETTLE_SAMPLES`` low-pass's reach (3 sigma) on either side.

    Parameters
    ----------
    world, before : (F,J,4,4) float
        The low-passed result and the result before it.
    motion : Motion
    chains : list of (hip, knee, ankle)
    plants : (F,C) bool
    spin : (F,C,3,3) float, optional
        The plants' turn with a turned detour (:func:`usdlattice.solve.ik.foot_ik`).

    Returns
    -------
    (F,J,4,4) float
    """
    F, C = plants.shape
    r = max(int(3 * K.SETTLE_SAMPLES + 0.5), 1)
    beta = np.zeros((F, C))
    offs = np.zeros((F, C, 3))
    P0 = motion.world[:, :, 3, :3]
    for c, (_, _, a) in enumerate(chains):
        d = before[:, a, 3, :3] - P0[:, a]
        drift = np.any(world[:, a, 3, :3] != before[:, a, 3, :3], axis=-1)
        for run in frame_runs(plants[:, c] & drift):
            beta[run, c] = 1.0
            offs[run, c] = d[run]
            for edge, step in ((run[0], -1), (run[-1], 1)):
                for i in range(1, r + 1):
                    f = edge + step * i
                    if not 0 <= f < F:
                        break
                    bf = float(_smoothstep(1.0 - i / (r + 1)))
                    if bf > beta[f, c]:
                        beta[f, c] = bf
                        offs[f, c] = d[f]
    if not beta.any():
        return world
    return foot_ik(world, motion.world, motion.parents, chains, beta, offs, spin=spin)


def _lock_plants(world, motion, chains, plants, plant, secs, speed, accel, bound,
                 fracs=None):
    """Plants that still slide (a joint of the foot drifts more than ``bound`` within
    it), held at one place: the ankle at the middle of its drift's extent, the foot in
    its source orientation (so the toes stay put too), by the leg IK
    (:func:`usdlattice.solve.ik.foot_ik`, as every plant is placed). A frame whose leg
    cannot reach that place (a straight leg at heel strike) stays short of it, and the
    place is taken again as the middle of where the ankles went, ``LOCK_PASSES`` times:
    the plant moves toward what its legs reach. The swing between two plants carries
    the corrections at its two ends, and blends the foot's orientation between them (a
    smoothstep across the swing); before a foot's first plant and after its last, the
    correction fades over as long as it needs at the performer's pace
    (:func:`usdlattice.solve.timing.ramp_seconds`, at least ``PLANT_BLEND_S``). No leg
    is stretched nearer straight than ``LOCK_STRAIGHT`` of its length unless it already
    was.

    Parameters
    ----------
    world : (F,J,4,4) float
    motion : Motion
    chains : list of (hip, knee, ankle)
    plants : (F,C) bool
        Each chain's planted frames.
    plant : (F,J) bool
        The planted joints (:func:`usdlattice.solve.measure.foot_plants`): a plant is
        held where one of its foot's joints drifts more than ``bound`` (m).
    secs : (F,) float
    speed, accel : float
        The source's fastest joint (m/s) and largest acceleration (m/s^2).
    bound : float

    Returns
    -------
    world : (F,J,4,4) float
        ``world`` itself where no plant drifts beyond ``bound``.
    locked : int
        Plants held.
    """
    F, C = plants.shape
    P0 = motion.world[:, :, 3, :3]
    runs = [frame_runs(plants[:, c]) for c in range(C)]
    feet = [[j for j in subtree(motion.parents, a) if plant[:, j].any()] for (_, _, a) in chains]

    def slides(c, run):     # any planted joint of the foot, as plant_slide measures it
        return any(spread(world[run[r], j, 3, :3] - P0[run[r], j]) > bound
                   for j in feet[c] for r in frame_runs(plant[run, j]))

    held = {(c, run[0]) for c in range(C) for run in runs[c] if slides(c, run)}
    out = world
    for _ in range(LOCK_PASSES if held else 0):
        beta = np.zeros((F, C))
        offs = np.zeros((F, C, 3))
        carry = np.zeros((F, C, 3))
        turn = np.zeros((F, C))
        for c, (h, k, a) in enumerate(chains):
            crs = runs[c]
            err = []        # the ankle's correction at each plant's first and last frame
            for run in crs:
                d = out[run, a, 3, :3] - P0[run, a]
                if (c, run[0]) not in held or spread(d) <= 1e-6 * bound:
                    err.append((np.zeros(3), np.zeros(3)))
                    continue
                mid = 0.5 * (d.min(axis=0) + d.max(axis=0))
                beta[run, c] = turn[run, c] = 1.0
                offs[run, c] = mid
                err.append((mid - d[0], mid - d[-1]))
            # the swing carries the corrections at both its ends, and blends the foot's
            # orientation between them (a smoothstep across it)
            for i in range(len(crs) - 1):
                e0, e1 = err[i][1], err[i + 1][0]
                t0, t1 = turn[crs[i][-1], c], turn[crs[i + 1][0], c]
                if not (t0 or t1):
                    continue
                s0, s1 = crs[i][-1], crs[i + 1][0]
                fr = np.arange(s0 + 1, s1)
                u = _smoothstep((secs[fr] - secs[s0]) / max(secs[s1] - secs[s0], 1e-12))
                carry[fr, c] = (1 - u)[:, None] * e0 + u[:, None] * e1
                turn[fr, c] = (1 - u) * t0 + u * t1
            # before the first plant and after the last, over the ramp the pace needs
            for edge, step, e in ((crs[0][0], -1, err[0][0]), (crs[-1][-1], 1, err[-1][1])) \
                    if crs else ():
                if turn[edge, c]:
                    fr, b = _ramp(secs, edge, step, fade_seconds(float(np.linalg.norm(e)),
                                                                 speed, accel, PLANT_BLEND_S,
                                                                 fracs=fracs))
                    carry[fr, c] = b[:, None] * e
                    turn[fr, c] = b
        if not beta.any():
            break
        # where the ankles go; no leg is stretched nearer straight than LOCK_STRAIGHT of
        # its length unless it already was (near straight, the knee of a two-bone IK
        # swings far for a small move of the ankle: a pop)
        for c, (h, k, a) in enumerate(chains):
            A = out[:, a, 3, :3]
            H = out[:, h, 3, :3]
            T = np.where(beta[:, c, None] > 0, P0[:, a] + offs[:, c], A + carry[:, c])
            L = np.linalg.norm(P0[:, k] - P0[:, h], axis=-1) + \
                np.linalg.norm(P0[:, a] - P0[:, k], axis=-1)
            reach = np.maximum(np.linalg.norm(A - H, axis=-1), (1.0 - LOCK_STRAIGHT) * L)
            dT = np.linalg.norm(T - H, axis=-1)
            T = H + (T - H) * np.minimum(1.0, reach / np.maximum(dT, 1e-12))[:, None]
            carry[:, c] = np.where((turn[:, c] > 0)[:, None], T - A, 0.0)
        out = foot_ik(out, motion.world, motion.parents, chains, np.zeros((F, C)), None,
                      carry=carry, turn=turn)
    return out, len(held)


def _paced_worse(P, R0, R1, secs, floor) -> bool:
    """Whether ``R1`` (F,J,3) misses a bound of the pace (the mean acceleration, the
    fastest joint, the largest one-frame acceleration, over the source ``P``'s) that
    ``R0`` meets, or misses it by more."""
    bounds = (K.ACCEL_RATIO_MAX, K.PEAK_SPEED_RATIO_MAX, K.PEAK_ACCEL_RATIO_MAX)
    return any(r1 > max(r0, b) for r0, r1, b in zip(_pace_ratios(P, R0, secs, floor),
                                                    _pace_ratios(P, R1, secs, floor), bounds))


def _turn_points(X, turn, pivot):
    """Points ``X`` (F,N,3) turned by ``turn`` (F,3,3) about ``pivot`` (F,3), per frame."""
    return pivot[:, None, :] + np.einsum("fij,fnj->fni", turn, X - pivot[:, None, :])


def _turn_world(world, turn, pivot):
    """World matrices (F,J,4,4), row-vector, turned by ``turn`` about ``pivot`` per frame."""
    out = world.copy()
    out[..., :3, :3] = np.einsum("fjik,flk->fjil", world[..., :3, :3], turn)
    out[..., 3, :3] = _turn_points(world[..., 3, :3], turn, pivot)
    return out


def _plant_turn(push, P, chains, plants, beta, turn, pivot, follow):
    """Each plant moved and turned with a detour as a whole: the path's turn and shift at
    the plant's middle frame, applied to its ankle on all its frames (on top of what the
    deformation pushes the ankle by, turned with it), and that turn for the foot. The push
    is the transform's at the middle frame on all the plant's frames
    (:func:`usdlattice.solve.ik.plant_offsets` takes one offset per plant); ``sweep`` is
    what the turn adds to it on the others, as the ankle lifts about the planted toes.

    Parameters
    ----------
    push : (F,J,3) float
        Targets minus the source (the turn and the shift included), modified copy returned.
    P : (F,J,3) float
    chains : list of (hip, knee, ankle)
    plants : (F,C) bool
    beta : (F,C) float
        The IK blends: their frames outside plants take the nearest plant's turn.
    turn : (F,3,3) float
    pivot, follow : (F,3) float

    Returns
    -------
    push : (F,J,3) float
    spin : (F,C,3,3) float
        Each plant's turn of its foot (identity off the plants and their blends).
    sweep : (F,C,3) float
        Zero off the plants.
    """
    F = len(P)
    push = push.copy()
    spin = np.broadcast_to(np.eye(3), (F, len(chains), 3, 3)).copy()
    sweep = np.zeros((F, len(chains), 3))
    for c, (_, _, a) in enumerate(chains):
        idx = np.flatnonzero(plants[:, c])
        if idx.size == 0:
            continue
        Qa = P[:, a] + push[:, a]
        # the deformation's own push of the ankle, in the source's frame
        d = np.einsum("fji,fj->fi", turn, Qa - follow - pivot) + pivot - P[:, a]
        for run in frame_runs(plants[:, c]):
            i = len(run) // 2           # the plant's middle frame
            m = run[i]
            X = P[run, a] + d[run] - pivot[m]
            rigid = pivot[m] + X @ turn[m].T + follow[m] - P[run, a]
            push[run, a] = rigid[i]
            sweep[run, c] = rigid - rigid[i]
            spin[run, c] = turn[m]
        blend = np.flatnonzero((beta[:, c] > 0) & ~plants[:, c])
        if blend.size:
            spin[blend, c] = spin[nearest_planted(idx, blend), c]
    return push, spin, sweep


def _blend_plants(pl: np.ndarray, secs: np.ndarray) -> np.ndarray:
    """Plant mask (F,) → blend weight with short smoothstep ramps around each plant."""
    out = pl.copy()
    F = len(pl)
    idx = np.flatnonzero(pl > 0)
    if idx.size == 0:
        return out
    for i in range(F):
        if pl[i] > 0:
            continue
        d = np.min(np.abs(secs[idx] - secs[i]))
        if d < PLANT_BLEND_S:
            out[i] = _smoothstep(1.0 - d / PLANT_BLEND_S)
    return out
