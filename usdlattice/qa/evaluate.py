"""The ``evaluate`` and ``render`` jobs: measure or picture any stage pair.

``evaluate_stages(SOURCE, RESULT)`` reads the same skeletons from both stages and
returns :func:`usdlattice.qa.metrics.evaluate` per skeleton, in meters. Obstacles
are read from the source stage; bones, feet and the ground come from the source
motion.
"""
from __future__ import annotations

import os

import numpy as np

from usdlattice.solve.body import body_points, joint_classes, require_body, rigid_bones
from usdlattice.errors import SkeletonError
from usdlattice.constants import BODY_RADIUS, MARGIN, ROM_MARGIN_DEG
from .metrics import evaluate, frame_eps
from .plausibility import plausibility


def _load(path, skeletons=None):
    from usdlattice.usd import read

    diags = []
    stage = read.open_stage(os.path.abspath(path), diags)
    info = read.stage_info(stage, path)
    return stage, info, read.select_skeletons(stage, path, skeletons)


def _made_from_another(source: str, r_stage) -> str:
    """The stage a usdlattice result was written from, where its provenance names one and
    ``source`` is not among the layers it lists; else ''."""
    import json
    import os

    from usdlattice.usd.write import MARKER

    for layer in r_stage.GetLayerStack(includeSessionLayers=False):
        if not layer.realPath:
            continue
        rec = (layer.customLayerData or {}).get(MARKER)   # the open layer's own record
        if not rec or "sources" not in rec:
            continue
        try:
            ids = json.loads(rec["sources"])
        except (TypeError, ValueError):
            return ""
        base = os.path.dirname(layer.realPath)
        listed = {os.path.realpath(i if os.path.isabs(i) else os.path.join(base, i))
                  for i in ids}
        if not listed or os.path.realpath(source) in listed:
            return ""
        return sorted(listed)[0] if len(listed) == 1 else \
            ", ".join(sorted(os.path.basename(x) for x in listed))
    return ""


def evaluate_stages(source: str, result: str, skeletons=None, obstacles=None,
                    body_radius: float | None = None, rom_margin: float | None = None) -> dict:
    """Metrics of ``result`` against ``source``.

    ``body_radius`` None: for each skeleton, the radius ``apply`` recorded in
    ``result``'s layers, else ``apply``'s default for the character's size
    (``BODY_RADIUS``, scaled for a toy or a giant: :func:`usdlattice.solve.size.default_scale`).
    ``rom_margin`` None: the one ``apply`` recorded, else ``ROM_MARGIN_DEG``.

    Returns
    -------
    dict
        ``{"source", "result", "body_radius_m" (the first skeleton's), "skeletons":
        [{"skeleton", "frames", "body_radius_m", ...metrics}], "warnings": [one line each]}``
        (a sphere left out as an enclosure, as ``apply`` leaves it out, is a warning)
    """
    from usdlattice.usd import read, scene
    from usdlattice.usd.readback import applied_settings

    s_stage, s_info, s_sel = _load(source, skeletons)
    r_stage, r_info, _ = _load(result, None)
    out = {"source": source, "result": result, "body_radius_m": body_radius, "skeletons": [],
           "warnings": []}
    other = _made_from_another(source, r_stage)
    if other:
        out["warnings"].append(f"{result}: usdlattice wrote it from {other}, not from {source}; "
                               "its measures against this source may mean nothing")
    for skel_prim, anim_prim in s_sel:
        sd = read.read_skeleton(s_stage, s_info, skel_prim, anim_prim)
        require_body(sd.motion)
        path = sd.motion.skeleton
        r_skel = r_stage.GetPrimAtPath(path)
        r_anim = r_stage.GetPrimAtPath(sd.anim.path)
        if not r_skel or not r_anim:
            raise SkeletonError(f"{result}: has no {path} (or its animation {sd.anim.path}) to "
                                "compare with the source")
        from usdlattice.solve import broadphase

        rd = read.read_skeleton(r_stage, r_info, r_skel, r_anim).motion
        if list(rd.joints) != list(sd.motion.joints):
            order = ", in another order" if sorted(rd.joints) == sorted(sd.motion.joints) else ""
            raise SkeletonError(
                f"{result}: its {path} has other joints than the source's ({rd.n_joints} "
                f"against {sd.motion.n_joints}{order}); evaluate a result against the stage "
                "it was made from")
        rec = applied_settings(r_stage, path)   # what apply recorded, where it made the result
        radius = _radius_for(sd.motion, body_radius, rec)
        if out["body_radius_m"] is None:
            out["body_radius_m"] = radius
        res_W = rd.world
        if rd.n_frames != sd.motion.n_frames or not np.allclose(rd.times, sd.motion.times):
            # compare at the source's times
            res_W = _resample(r_stage, r_info, r_skel, sd.motion.times)
        res_P = res_W[:, :, 3, :3]
        P = sd.motion.positions
        # the broad phase: only spheres near the source or the result can count
        sset = scene.read_sphere_set(s_stage, s_info, sd.motion.times, obstacles,
                                     own=[sd.motion.skeleton])
        reach = broadphase.reach_for(P, sd.motion.up, radius, 0.0)
        # (a sphere holding the whole source body on every frame is no obstacle: apply's rule)
        obst, _, enclosed = broadphase.near_obstacles(sset, [P, res_P], reach, radius,
                                                      sd.motion.up)
        if enclosed.size:
            out["warnings"].append(f"{path}: {broadphase.enclosure_note(sset, enclosed)}")
        bones, _ = rigid_bones(P, sd.motion.parents, sd.motion.world)
        chained, in_body = joint_classes(P, sd.motion.parents, sd.motion.world)
        ground = float(body_points(P, in_body)[..., sd.motion.up].min())
        m = evaluate(P, res_P, bones, obst, radius, sd.motion.up, ground, sd.motion.times,
                     s_info.tcps, in_body)
        m["plausibility"] = plausibility(sd.motion.world, res_W, sd.motion.skel_world,
                                         sd.motion.parents, chained, in_body,
                                         sd.motion.times / float(s_info.tcps), sd.motion.up,
                                         ground, sd.motion.joints,
                                         _recorded(rec, "rom_margin_deg", rom_margin,
                                                   ROM_MARGIN_DEG))
        # (what the skin leaves out that moves its points more than apply's default margin)
        for note in _measure_skin(m, r_skel, sd, res_W, bones, obst, r_info.meters_per_unit,
                                  frame_eps(P, in_body, sd.motion.up, ground),
                                  radius * (MARGIN / BODY_RADIUS)):
            out["warnings"].append(f"{path}: {note}")
        # the whole time codes a renderer draws between keys denser than them, off them
        between = between_keys_penetration(s_stage, s_info, skel_prim, r_stage, r_info, r_skel,
                                           sd.motion, obstacles, bones, radius,
                                           frame_eps(P, in_body, sd.motion.up, ground))
        if between is not None:
            m["between_keys_penetration_m"] = between
            body = m.get("skin_penetration_m", m["penetration_m"])
            note = between_keys_note(between, body["after"]["max"], "skin" in between)
            if note:
                out["warnings"].append(f"{path}: {note}")
        m.update({"skeleton": path, "frames": sd.motion.n_frames, "body_radius_m": radius})
        out["skeletons"].append(m)
    if out["body_radius_m"] is None:
        out["body_radius_m"] = BODY_RADIUS
    return out


def between_keys_penetration(s_stage, s_info, skel_prim, r_stage, r_info, r_skel, motion,
                             obstacles, bones, radius, eps, body=None):
    """The capsules' penetration at the whole time codes a renderer draws between the
    frames (:func:`usdlattice.usd.read.drawn_between`: keys denser than whole time codes
    and off them, which ``apply`` deforms as they are), source and result sampled there by
    UsdSkel; ``None`` where there are none.

    Where meshes are bound, ``"skin"`` holds the same for the skinned mesh (its deepest
    point per frame and obstacle, :func:`usdlattice.solve.skin.skin_penetration`);
    ``body``: that mesh fitted to ``bones`` (a :class:`usdlattice.solve.skin.SkinBody`)
    when already known, else it is read and fitted here.

    Returns
    -------
    dict or None
        ``{"times": W, "before": summary, "after": summary[, "skin": {"before", "after",
        "vertices"}]}`` (:func:`usdlattice.solve.body.summarize`).
    """
    from usdlattice.solve import broadphase
    from usdlattice.solve.body import frame_penetration, summarize
    from usdlattice.usd import read, scene

    wt = read.drawn_between(motion.times, s_info.frame_step)
    if not wt.size:
        return None
    PW = _resample(s_stage, s_info, skel_prim, wt)
    RW = _resample(r_stage, r_info, r_skel, wt)
    P, R = PW[:, :, 3, :3], RW[:, :, 3, :3]
    sset = scene.read_sphere_set(s_stage, s_info, wt, obstacles, own=[motion.skeleton])
    reach = broadphase.reach_for(P, motion.up, radius, 0.0)
    obst, _, _ = broadphase.near_obstacles(sset, [P, R], reach, radius, motion.up)
    out = {"times": int(wt.size),
           "before": summarize(frame_penetration(P, bones, obst, radius), eps),
           "after": summarize(frame_penetration(R, bones, obst, radius), eps)}
    if body is None:
        skin = _skin_of(skel_prim, motion.joints, s_info.meters_per_unit)
        if skin is not None:
            from usdlattice.solve.skin import fit_skin

            body = fit_skin(skin, motion.world, bones)
    if body is not None:
        from usdlattice.solve.skin import skin_penetration

        out["skin"] = skin_penetration(body, PW, RW, obst, eps=eps)
    return out


def between_keys_note(between: dict, at_frames: float, skin: bool = False) -> str:
    """A warning where the result is deeper than ``eps`` at the whole time codes between
    its keys (:func:`between_keys_penetration`) and deeper there than at its frames
    (``at_frames``, m); else an empty string. ``skin``: the skinned mesh's measure (where
    it is the body), else the capsules'."""
    after = between["skin"]["after"] if skin and "skin" in between else between["after"]
    if after["frames"] == 0 or after["max"] <= at_frames:
        return ""
    return (f"at {after['frames']} of the {between['times']} whole time codes a renderer "
            "draws between the keys (denser than whole time codes and off them; apply "
            f"deforms the keys), the result goes up to {after['max'] * 100:.1f} cm into the "
            f"obstacles, against {at_frames * 100:.1f} cm at its keys")


def _measure_skin(m, skel_prim, sd, res_W, bones, obst, meters_per_unit, eps, margin):
    """``m["skin_penetration_m"]``: the result's bound meshes (skinned with the source's and
    the result's joints) against the obstacles, when meshes are bound; returns the lines
    of what the skin leaves out that moves its points more than ``margin`` (m)."""
    from usdlattice.solve.skin import fit_skin, skin_penetration
    from usdlattice.usd.skin import read_skin

    skin = read_skin(skel_prim, sd.motion.joints, meters_per_unit)
    if skin is not None:
        from usdlattice.usd.skin import unmodeled_notes

        notes = unmodeled_notes(skin, margin)
        body = fit_skin(skin, sd.motion.world, bones)
        m["skin_penetration_m"] = skin_penetration(body, sd.motion.world, res_W, obst, eps=eps)
        return notes
    return []


def _skin_of(skel_prim, joints, meters_per_unit):
    """The meshes bound to the Skeleton (``joints``: its joint paths), when they have faces
    to draw (else None)."""
    from usdlattice.usd.skin import read_skin

    skin = read_skin(skel_prim, joints, meters_per_unit)
    return skin if skin is not None and len(skin.faces) else None


def _resample(stage, info, skel_prim, times):
    from usdlattice.usd.read import _sample_world

    return _sample_world(stage, info, skel_prim, times)


def format_table(result: dict) -> str:
    """Human-readable table of :func:`evaluate_stages`' result."""
    lines = [f"source {result['source']}", f"result {result['result']}",
             f"body radius {result['body_radius_m']:.3f} m", ""]
    for s in result["skeletons"]:
        b, a = s["penetration_m"]["before"], s["penetration_m"]["after"]
        lines += [
            f"{s['skeleton']} ({s['frames']} frames)",
            f"  {'metric':<28}{'source':>12}{'result':>12}",
            f"  {'penetration sum (m)':<28}{b['sum']:>12.4f}{a['sum']:>12.4f}",
            f"  {'penetration max (m)':<28}{b['max']:>12.4f}{a['max']:>12.4f}",
            f"  {'frames > 5 mm':<28}{b['frames']:>12d}{a['frames']:>12d}",
        ]
        if "skin_penetration_m" in s:
            sb, sa = s["skin_penetration_m"]["before"], s["skin_penetration_m"]["after"]
            lines += [
                f"  {'skin deepest vertex (m)':<28}{sb['max']:>12.4f}{sa['max']:>12.4f}",
                f"  {'skin frames > 5 mm':<28}{sb['frames']:>12d}{sa['frames']:>12d}",
            ]
        if "between_keys_penetration_m" in s:
            bk = s["between_keys_penetration_m"]
            lines.append(f"  {'between keys max (m)':<28}{bk['before']['max']:>12.4f}"
                         f"{bk['after']['max']:>12.4f}  ({bk['times']} whole time codes)")
            if "skin" in bk:
                sk = bk["skin"]
                lines.append(f"  {'  skin, between keys (m)':<28}{sk['before']['max']:>12.4f}"
                             f"{sk['after']['max']:>12.4f}")
        lines += [
            f"  {'foot slip max (m)':<28}{'':>12}{s['foot_slip_m']['max']:>12.4f}",
            f"  {'plant shift max (m)':<28}{'':>12}{s['plant_shift_m']['max']:>12.4f}",
            f"  {'idle displacement (m)':<28}{'':>12}{s['idle_displacement_m']['mean']:>12.4f}",
            f"  {'  of it, the pose (m)':<28}{'':>12}{s['idle_displacement_m']['pose_mean']:>12.4f}",
            f"  {'acceleration ratio':<28}{'':>12}{s['acceleration_ratio']:>12.3f}",
            f"  {'bone length change (rel)':<28}{'':>12}{s['bone_length_change']['max_relative']:>12.2e}",
        ]
        pl = s.get("plausibility")
        if pl:
            rev = ", ".join(f"{k} {v}" for k, v in pl["hinge_reversals"].items()) or "none"
            lines += [
                f"  {'hinge reversal frames':<28}{'':>12}{pl['hinge_reversal_frames']:>12d}  ({rev})",
                f"  {'twist change max (deg)':<28}{'':>12}{pl['twist_change_deg']['max']:>12.1f}",
                f"  {'range-of-motion excess (deg)':<28}{'':>12}{pl['rom_excess_deg']['max']:>12.1f}",
                f"  {'peak acceleration ratio':<28}{'':>12}{pl['peak_acceleration_ratio']:>12.3f}",
                f"  {'fastest joint ratio':<28}{'':>12}{pl['peak_speed_ratio']:>12.3f}",
                f"  {'hips drop (m)':<28}{'':>12}{pl['hips_drop_m']:>12.4f}",
            ]
        lines += [
            "",
        ]
    return "\n".join(lines)


def _recorded(rec, key, given, default):
    """``given``; when None, the setting ``key`` of ``rec`` (what ``apply`` recorded for a
    skeleton, :func:`usdlattice.usd.readback.applied_settings`) where it is a finite
    number, not negative; else ``default``."""
    if given is not None:
        return float(given)
    v = (rec or {}).get(key)
    if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v >= 0:
        return float(v)
    return default


def _radius_for(motion, body_radius, rec=None):
    """``body_radius``; when None, the radius ``apply`` recorded for this skeleton
    (``rec``), else ``apply``'s default for the character's size."""
    r = _recorded(rec, "body_radius_m", body_radius, None)
    if r is not None and r > 0:
        return r
    from usdlattice.solve.size import default_scale

    return BODY_RADIUS * default_scale(motion.positions, motion.parents, motion.world)


def render_stage(path: str, out: str, frames=None, skeleton=None, body_radius: float | None = None):
    """QA contact sheet of a stage, or of a ``STEM.deformed.usda`` against its source.

    Where meshes are bound to the Skeleton the sheet draws the skinned mesh and its
    penetration (the deepest skinned vertex); capsules of ``body_radius`` otherwise."""
    from usdlattice.types import QAData
    from usdlattice.usd import read, readback, scene

    stage, info, sel = _load(path, [skeleton] if skeleton else None)
    skel_prim, anim_prim = sel[0]
    sd = read.read_skeleton(stage, info, skel_prim, anim_prim)
    require_body(sd.motion)
    source_P = sd.motion.positions
    source_W = sd.motion.world
    body_radius = _radius_for(sd.motion, body_radius,
                              readback.applied_settings(stage, sd.motion.skeleton))
    src_path = readback.source_of(stage)
    if src_path is not None:
        s_stage = read.open_stage(src_path)
        s_info = read.stage_info(s_stage, src_path)
        s_skel = s_stage.GetPrimAtPath(sd.motion.skeleton)
        s_anim = s_stage.GetPrimAtPath(sd.anim.path)
        if s_skel and s_anim:
            source_W = read.read_skeleton(s_stage, s_info, s_skel, s_anim).motion.world
            source_P = source_W[:, :, 3, :3]
    from usdlattice.solve import broadphase

    # the broad phase: the sheet shows the spheres near the source or the result
    sset = scene.read_sphere_set(stage, info, sd.motion.times, own=[sd.motion.skeleton])
    reach = broadphase.reach_for(source_P, sd.motion.up, body_radius, 0.0)
    obst = broadphase.near_obstacles(sset, [source_P, sd.motion.positions], reach,
                                     body_radius, sd.motion.up)[0]
    bones, _ = rigid_bones(source_P, sd.motion.parents, source_W)
    _, in_body = joint_classes(source_P, sd.motion.parents, source_W)
    from usdlattice.solve.body import frame_penetration

    skin = _skin_of(skel_prim, sd.motion.joints, info.meters_per_unit)
    if skin is not None:    # the skinned mesh is the body: its depth, drawn per vertex
        from usdlattice.solve.skin import fit_skin

        fitted = fit_skin(skin, source_W, bones)
        pb = fitted.frame_penetration(source_W, obst)
        pa = fitted.frame_penetration(sd.motion.world, obst)
    else:
        pb = frame_penetration(source_P, bones, obst, body_radius)
        pa = frame_penetration(sd.motion.positions, bones, obst, body_radius)
    ground = float(body_points(source_P, in_body)[..., sd.motion.up].min())
    lat = readback.read_lattice(stage, info.meters_per_unit, str(skel_prim.GetPath()))
    if lat is None:
        from usdlattice.solve.lattice import build

        sel_P = body_points(source_P, in_body)
        L = build(sel_P.reshape(-1, 3).min(0), sel_P.reshape(-1, 3).max(0), 0.1, sd.motion.up,
                  ground, pad=body_radius, max_vertices=2_000_000)
        V = L.vertices()
        lat = (V, V, np.zeros((0, 2, 3)), np.zeros((0, 3)), L.shape)
    rest, deformed, seg, pinned, shape = lat
    F = sd.motion.n_frames
    qa = QAData(times=sd.motion.times, tcps=info.tcps, up=sd.motion.up, parents=sd.motion.parents,
                bones=bones, body_radius=body_radius, source=source_P,
                result=sd.motion.positions, centers=obst.centers, radii=obst.radii,
                pen_before=pb.max(axis=1) if pb.size else np.zeros(F),
                pen_after=pa.max(axis=1) if pa.size else np.zeros(F), ground=ground,
                lattice_shape=shape, lattice_rest=rest, lattice_deformed=deformed,
                constraint_rest=seg[:, 0], constraint_target=seg[:, 1], pinned=pinned,
                title=os.path.basename(path), skin=skin,
                source_world=source_W if skin is not None else None,
                result_world=sd.motion.world if skin is not None else None,
                groups=QAData.groups_of(obst.names))
    from . import render

    d = os.path.dirname(os.path.abspath(out))
    os.makedirs(d, exist_ok=True)
    return render.contact_sheet(qa, out, frames=frames)
