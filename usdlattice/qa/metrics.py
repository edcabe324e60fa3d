"""Metrics stage: how well a result avoids, and what else it changed (meters).

Used by ``apply --report`` and ``usdlattice evaluate``. Pure NumPy.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from usdlattice.solve.body import capsule_penetration, frame_penetration, summarize
from usdlattice.solve.feet import body_height, length_scale, planted
from usdlattice.solve.measure import (acceleration_ratio, distance_to_obstacles,  # noqa: F401
                                      foot_plants, idle_frames, idle_pose_change,
                                      mean_acceleration, plant_slide)


def _size_scale(src_P, in_body, up, ground) -> float:
    """:func:`usdlattice.solve.feet.length_scale` of the body joints ``src_P[:, in_body]``
    (``(F,J,3)``) above ``ground`` (a height or a ground mesh); 1 for an empty clip."""
    if not src_P.shape[0]:
        return 1.0
    base = float(ground.height(src_P.reshape(-1, 3)).min()) if hasattr(ground, "height") else ground
    return length_scale(src_P[:, np.asarray(in_body, bool)], up, base)


def frame_eps(src_P, in_body, up, ground) -> float:
    """The depth (m) beyond which a frame counts as penetrating: ``PEN_FRAME_EPS`` for the
    character's size (as :func:`evaluate` counts the capsules' frames)."""
    return K.PEN_FRAME_EPS * _size_scale(src_P, in_body, up, ground)


def evaluate(src_P, res_P, bones, obstacles, body_radius, up, ground, times, tcps,
             in_body=None) -> dict:
    """All metrics of a result against its source.

    Parameters
    ----------
    src_P, res_P : (F,J,3) float
    bones : (B,2) int
        Body capsules (rigid bones of the source).
    obstacles : Obstacles
    body_radius : float
    up : int
    ground : float
    times : (F,) float
        Time codes.
    tcps : float
    in_body : (J,) bool, optional

    Returns
    -------
    dict
        ``penetration_m`` (before/after sum, max, frames), ``foot_slip_m`` (max, mean:
        how far a planted foot slides during its plant, see :func:`plant_slide`),
        ``plant_shift_m`` (max, mean distance of planted feet from where the source
        planted them: a plant moved as a whole counts here, not as slip),
        ``idle_displacement_m``, ``acceleration_ratio``, ``bone_length_change``
        (max absolute m and relative).
    """
    F, J = src_P.shape[:2]
    in_body = np.ones(J, bool) if in_body is None else in_body
    scale = _size_scale(src_P, in_body, up, ground)
    before = frame_penetration(src_P, bones, obstacles, body_radius)
    after = frame_penetration(res_P, bones, obstacles, body_radius)
    out = {"penetration_m": {"before": summarize(before, K.PEN_FRAME_EPS * scale),
                             "after": summarize(after, K.PEN_FRAME_EPS * scale)}}
    secs = np.asarray(times, float) / float(tcps)
    feet, plant = foot_plants(src_P, up, ground, secs, in_body)
    dvec = res_P - src_P
    disp = np.linalg.norm(dvec, axis=-1)
    slide = plant_slide(dvec, plant, src_P, up)
    out["foot_slip_m"] = {"max": float(slide.max()) if slide.size else 0.0,
                          "mean": float(slide.mean()) if slide.size else 0.0,
                          "planted_samples": int(plant.sum())}
    shift = disp[plant]
    out["plant_shift_m"] = {"max": float(shift.max()) if shift.size else 0.0,
                            "mean": float(shift.mean()) if shift.size else 0.0}
    # idle frames: the source body is far from every obstacle
    idle = idle_frames(src_P, bones, obstacles, body_radius, scale)
    sel = disp[idle][:, in_body] if np.any(idle) else np.zeros((0, 0))
    pose = idle_pose_change(dvec[idle], in_body, up) if np.any(idle) else np.zeros((0, 0))
    out["idle_displacement_m"] = {"mean": float(sel.mean()) if sel.size else 0.0,
                                  "max": float(sel.max()) if sel.size else 0.0,
                                  "frames": int(idle.sum()),
                                  "pose_mean": float(pose.mean()) if pose.size else 0.0}
    out["acceleration_ratio"] = acceleration_ratio(src_P[:, in_body], res_P[:, in_body], secs,
                                                   K.ACCEL_FLOOR * scale)
    out["mean_acceleration_m_s2"] = {"source": mean_acceleration(src_P[:, in_body], secs),
                                     "result": mean_acceleration(res_P[:, in_body], secs)}
    if len(bones):
        Ls = np.linalg.norm(src_P[:, bones[:, 1]] - src_P[:, bones[:, 0]], axis=-1)
        Lr = np.linalg.norm(res_P[:, bones[:, 1]] - res_P[:, bones[:, 0]], axis=-1)
        dL = np.abs(Lr - Ls)
        out["bone_length_change"] = {"max_m": float(dL.max()),
                                     "max_relative": float((dL / np.maximum(Ls, 1e-9)).max())}
    else:
        out["bone_length_change"] = {"max_m": 0.0, "max_relative": 0.0}
    return out


__all__ = ["evaluate", "planted", "body_height", "distance_to_obstacles", "acceleration_ratio",
           "capsule_penetration", "plant_slide", "mean_acceleration"]
