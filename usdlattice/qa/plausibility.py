"""Would a TD keep it? Hinges, twist, range of motion, pops, haste and the hips' drop.

Pure NumPy; used by ``apply --report`` and ``usdlattice evaluate`` (``metrics["plausibility"]``)
and by ``scripts/stress.py``. Every measure compares the result with its own source:

- **hinge reversals**: frames where a knee or elbow (:func:`usdlattice.solve.limits.find_hinges`)
  bends the other way than the source at that frame, judged in the upper bone's own frame,
  both bends over ``HINGE_BEND_DEG``;
- **twist change**: the swing-twist twist, about the joint's own bone, of the change of its
  local rotation from the source (degrees, largest per joint);
- **range-of-motion excess**: how far (degrees) a joint's local rotation leaves the clip's
  own per-axis range widened by the margin (joints below the root only);
- **peak acceleration / peak speed ratio**: the result's largest one-frame joint
  acceleration and fastest joint over the source's;
- **hips drop**: the largest drop of the hips below their source height (m);
- **heading change**: for a character that travels, the largest angle between the
  result's and the source's pelvis heading in the ground plane (their horizontal
  velocities averaged over ``HEADING_CHANGE_S``): how sharply a path detour turns. No
  bound of issue 14 measures it; a TD sees it.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from usdlattice.solve.feet import length_scale
from usdlattice.solve.limits import Limits, local_rotations
from usdlattice.solve.path import heading_change, hips_drop, hips_joint
from usdlattice.solve.pose import matrix_to_quat
from usdlattice.solve.timing import joint_kinematics


def plausibility(W_src, W_res, skel_world, parents, chained, in_body, secs, up, ground,
                 names=None, rom_margin_deg=K.ROM_MARGIN_DEG, limits=None) -> dict:
    """Plausibility of a result against its source.

    Parameters
    ----------
    W_src, W_res : (F,J,4,4) float
        World matrices (meters).
    skel_world : (F,4,4) float
    parents : (J,) int
    chained, in_body : (J,) bool
    secs : (F,) float
        Sample times, seconds.
    up : int
    ground : float
    names : list of str, optional
    rom_margin_deg : float
    limits : Limits, optional
        Reuse limits learnt from this source.

    Returns
    -------
    dict
        ``hinge_reversal_frames`` (total frames with any reversed hinge) and
        ``hinge_reversals`` ({joint: frames}), ``hinges`` (names), ``twist_change_deg``
        (max, and ``by_joint`` above 1 degree), ``rom_excess_deg`` (max, ``by_joint``),
        ``peak_acceleration_ratio``, ``peak_speed_ratio``, ``hips_drop_m``, ``hips``,
        ``heading_change_deg`` (:func:`heading_change`: ``max`` and the ``frame`` it is at,
        ``None`` where the character does not travel), and ``frames`` ({"hinge", "twist", "pop"}: frame indices to mark).
    """
    F, J = W_src.shape[:2]
    names = [str(n).split("/")[-1] for n in (names or [f"joint{j}" for j in range(J)])]
    lim = limits or Limits(W_src, skel_world, parents, chained, names, rom_margin_deg)
    L, R = local_rotations(W_res, skel_world, np.asarray(parents))
    q = matrix_to_quat(R)
    out = {"hinges": [names[j] for j in lim.hinges]}
    # hinges
    rev_any = np.zeros(F, bool)
    per = {}
    if lim.hinges.size:
        rev = lim.reversed_hinges(L, R)
        rev_any = rev.any(axis=1)
        per = {names[j]: int(rev[:, i].sum()) for i, j in enumerate(lim.hinges) if rev[:, i].any()}
    out["hinge_reversal_frames"] = int(rev_any.sum())
    out["hinge_reversals"] = per
    # twist about the bone, range of motion (limited joints only)
    tw = np.degrees(lim.twist_change(q))
    ex = np.degrees(lim.rom_excess(q))
    ex[:, ~lim.limited] = 0.0
    out["twist_change_deg"] = {"max": float(tw.max()) if tw.size else 0.0,
                               "by_joint": {names[j]: round(float(tw[:, j].max()), 2)
                                            for j in range(J) if tw[:, j].max() > 1.0}}
    out["rom_excess_deg"] = {"max": float(ex.max()) if ex.size else 0.0,
                             "margin_deg": float(rom_margin_deg),
                             "by_joint": {names[j]: round(float(ex[:, j].max()), 2)
                                          for j in range(J) if ex[:, j].max() > 1.0}}
    # pops and haste, on the body joints
    body = np.asarray(in_body, bool) if np.any(in_body) else np.ones(J, bool)
    Ps, Pr = W_src[:, body, 3, :3], W_res[:, body, 3, :3]
    # the floors scale with the character, as the method's (a 12 cm toy, a giant)
    scale = length_scale(Ps, up, float(ground) if not hasattr(ground, "height") else
                         float(ground.height(Ps.reshape(-1, 3)).min()))
    if F >= 3:
        vs, as_ = joint_kinematics(Ps, secs)
        vr, ar = joint_kinematics(Pr, secs)
        a_ref = max(float(as_.max()), K.ACCEL_FLOOR * scale)
        out["peak_acceleration_ratio"] = float(ar.max() / a_ref)
        out["peak_speed_ratio"] = float(vr.max() / max(float(vs.max()), 1e-9))
        pop = np.zeros(F, bool)
        pop[1:-1] = ar.max(axis=1) > K.PEAK_ACCEL_RATIO_MAX * a_ref
    else:
        out["peak_acceleration_ratio"] = out["peak_speed_ratio"] = 1.0
        pop = np.zeros(F, bool)
    # the hips
    hj, out["hips_drop_m"] = hips_drop(W_src[:, :, 3, :3], W_res[:, :, 3, :3], parents,
                                       in_body, up)
    out["hips"] = names[hj]
    ang, f = heading_change(W_src[:, :, 3, :3], W_res[:, :, 3, :3], parents, in_body, up, secs,
                            scale)
    out["heading_change_deg"] = {"max": ang, "frame": f}
    out["frames"] = {"hinge": np.flatnonzero(rev_any).tolist(),
                     "twist": np.flatnonzero(tw.max(axis=1) > K.TWIST_LIMIT_DEG).tolist(),
                     "pop": np.flatnonzero(pop).tolist()}
    return out


def bounds_met(m: dict, acceleration_ratio: float, body_height: float) -> dict:
    """Which plausibility bounds of issue 14 a result meets (name -> bool)."""
    return {"accel_mean": acceleration_ratio <= K.ACCEL_RATIO_MAX,
            "accel_peak": m["peak_acceleration_ratio"] <= K.PEAK_ACCEL_RATIO_MAX,
            "speed_peak": m["peak_speed_ratio"] <= K.PEAK_SPEED_RATIO_MAX,
            "hinge": m["hinge_reversal_frames"] == 0,
            "twist": m["twist_change_deg"]["max"] <= K.TWIST_LIMIT_DEG,
            "hips": m["hips_drop_m"] <= K.HIPS_DROP_FRAC * body_height}


__all__ = ["plausibility", "hips_joint", "bounds_met", "heading_change"]
