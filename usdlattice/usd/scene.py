"""Obstacles stage: the scene's spheres, other characters' capsules and the ground mesh.

All arrays are in meters, in the stage's axes, sampled at the motion's time codes.
"""
from __future__ import annotations

import math

import numpy as np

from usdlattice.errors import ObstacleError, SkeletonError
from usdlattice.solve.broadphase import SphereSet
from usdlattice.types import Obstacles

from .read import _FAR, StageInfo, _parents, _predicate, _sample_world, _squash, _tf_detail, find_skeletons


def read_obstacles(stage, info: StageInfo, times: np.ndarray, roots=None, warn=None,
                   skip_prims=()) -> Obstacles:
    """Sphere obstacles sampled at ``times`` (every sphere; see :func:`read_sphere_set`)."""
    sset = read_sphere_set(stage, info, times, roots, warn, skip_prims)
    return sset.take(np.arange(sset.n_spheres))


def read_sphere_set(stage, info: StageInfo, times: np.ndarray, roots=None, warn=None,
                    skip_prims=(), own=()) -> SphereSet:
    """Sphere obstacles sampled at ``times``, still ones read and stored once.

    Parameters
    ----------
    times : (F,) float
        Stage time codes.
    roots : list of str, optional
        Only spheres under these paths (``--obstacles``).
    warn : callable, optional
        Receives one-line warnings.
    skip_prims : iterable of str
        Paths to leave out (e.g. the character's own geometry).
    own : iterable of str
        The Skeletons being deformed: a sphere skinned by one is part of that body, never
        an obstacle. A sphere skinned by another Skeleton (a prop another character holds)
        is one when asked for (under ``roots``, or ``usdlattice:enabled`` authored true),
        and moves as UsdSkel skins it (``SkinningQuery.ComputeSkinnedTransform``).

    Returns
    -------
    SphereSet
        Cull it to the spheres near a body with :meth:`SphereSet.near` and
        :meth:`SphereSet.take` before building dense arrays.

    Notes
    -----
    The cost grows with what is animated, not with frames x spheres: a sphere's
    radius, transform and visibility are each read once (at the first time) unless
    that value (or, for the transform and visibility, an ancestor's) might vary in
    time; only those are read per frame, all spheres' transforms at one time through
    one ``UsdGeom.XformCache`` (ancestors computed once), and the checks and the
    conversion to meters run on NumPy arrays. Subtrees outside ``roots`` or inside
    ``skip_prims`` are pruned from the traversal.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    warn = warn or (lambda msg: None)
    mpu = info.meters_per_unit
    if roots:
        for r in roots:
            p = stage.GetPrimAtPath(r) if Sdf.Path.IsValidPathString(r) else None
            if not p or not p.IsValid():
                raise ObstacleError(f"--obstacles {r}: no such prim on the stage")
            if not p.IsActive():
                raise ObstacleError(f"--obstacles {r}: the prim is inactive (active = false), "
                                    "so nothing under it is on the stage; activate it or name "
                                    "another")
            if not p.IsDefined():
                raise ObstacleError(f"--obstacles {r}: the prim is only an over (nothing defines "
                                    "it), so nothing under it is on the stage; name a defined "
                                    "prim")
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    F = len(times)
    found = _find_spheres(stage, roots, skip_prims, warn, own)
    found = _expand_shapes(found, float(times[0]) if F else 0.0, mpu, warn)
    S = len(found)
    names = [sp.path for sp in found]
    r_vary = np.array([sp.r_vary for sp in found], bool)
    x_vary = np.array([sp.x_vary for sp in found], bool)
    v_vary = np.array([sp.v_vary for sp in found], bool)
    varying = r_vary | x_vary | v_vary
    errs = {}  # (sphere, time) -> ("radius", raw value) or ("transform", Tf error)

    # every value that does not vary: read once, at the first time
    t0 = float(times[0]) if F else 0.0
    tc0 = Usd.TimeCode(t0) if F else Usd.TimeCode.Default()
    xc = UsdGeom.XformCache(tc0)
    M0 = np.full((S, 4, 4), np.nan)
    R0 = np.full(S, np.nan)
    V0 = np.ones(S, bool)
    ids = np.flatnonzero(~x_vary)
    M0[ids] = _pre(found, ids, _world_matrices(xc, found, ids, t0, errs))
    ids = np.flatnonzero(~r_vary)
    R0[ids] = _radii(found, ids, tc0, t0, errs)
    ids = np.flatnonzero(~v_vary)
    V0[ids] = _visible_once(found, ids, tc0)
    # the varying spheres at every time, only what varies read again
    mi = np.flatnonzero(varying)
    Mm = np.repeat(M0[mi][None], F, axis=0)
    Rm = np.repeat(R0[mi][None], F, axis=0)
    Vm = np.repeat(V0[mi][None], F, axis=0)
    jx, jr, jv = (np.flatnonzero(a[mi]) for a in (x_vary, r_vary, v_vary))
    xs = [found[s].prim for s in mi[jx].tolist()]
    skins = [getattr(found[s], "skin", None) for s in mi[jx].tolist()]
    rs = [found[s].radius for s in mi[jr].tolist()]
    vs = [UsdGeom.Imageable(found[s].prim) for s in mi[jv].tolist()]
    mats, raw_r, vis = [], [], []
    dead = [False] * len(xs)  # a sphere whose transform failed is not asked again
    nan = Gf.Matrix4d(float("nan"))
    inv = UsdGeom.Tokens.invisible
    xc_t = UsdGeom.XformCache()  # one cache, moved from time to time
    for t in times.tolist():
        tc = Usd.TimeCode(t)
        if xs:
            xc_t.SetTime(tc)
            for k, prim in enumerate(xs):
                if dead[k]:
                    mats.append(nan)
                    continue
                try:
                    sk = skins[k]
                    if sk is not None:  # skinned: in skeleton space, then the Skeleton's world
                        q, skel_q, skel_prim = sk
                        m = q.ComputeSkinnedTransform(skel_q.ComputeSkinningTransforms(tc), tc)
                        mats.append(m * xc_t.GetLocalToWorldTransform(skel_prim))
                    else:
                        mats.append(xc_t.GetLocalToWorldTransform(prim))
                except Exception as exc:  # noqa: BLE001 - Tf.ErrorException
                    errs[(int(mi[jx[k]]), t)] = ("transform", exc)
                    dead[k] = True
                    mats.append(nan)
        for a in rs:
            raw_r.append(a.Get(tc))
        for img in vs:
            vis.append(img.ComputeVisibility(tc) != inv)
    if xs:
        Mm[:, jx] = _pre(found, mi[jx], np.array(Vt.Matrix4dArray(mats), np.float64)
                         .reshape(F, len(xs), 4, 4))
    if rs:
        who = np.broadcast_to(mi[jr], (F, len(rs))).ravel().tolist()
        when = np.repeat(times, len(rs)).tolist()
        Rm[:, jr] = np.array([_radius_value(r, s, t, errs) for r, s, t in
                              zip(raw_r, who, when)], np.float64).reshape(F, len(rs))
    if vs:
        Vm[:, jv] = np.array(vis, bool).reshape(F, len(vs))

    # checks and meters on arrays: the still spheres as one sample, the varying ones as F
    pad = np.array([sp.padding for sp in found], np.float64)
    si = np.flatnonzero(~varying)
    groups = [(si, times[:1] if F else np.zeros(1), M0[si][None], R0[si][None], V0[si][None]),
              (mi, times, Mm, Rm, Vm)]
    checked = [_check_samples(idx, gt, M, R, V, pad[idx], mpu, errs)
               for idx, gt, M, R, V in groups]
    # USD reads a sphere at a time: warnings up to the first sphere that fails, then its error
    first = S
    for (idx, *_), ck in zip(groups, checked):
        bad = np.flatnonzero(ck["first_bad"] < ck["kind"].shape[0])
        if bad.size:
            first = min(first, int(idx[bad].min()))
    warned = np.zeros(S, bool)
    for (idx, *_), ck in zip(groups, checked):
        warned[idx] = ck["warn"]
    said = set()
    for s in np.flatnonzero(warned[:first + 1]).tolist():
        if names[s] not in said:   # (a shape's spheres share its name: said once)
            said.add(names[s])
            warn(f"{names[s]}: non-uniform scale makes an ellipsoid; using its bounding "
                 "sphere")
    if first < S:
        g = 0 if not varying[first] else 1
        idx, gt = groups[g][0], groups[g][1]
        j = int(np.searchsorted(idx, first))
        ck = checked[g]
        f = int(ck["first_bad"][j])
        raise _sample_error(names[first], float(gt[f]), int(ck["kind"][f, j]),
                            float(groups[g][3][f, j]), ck["centers"][f, j], ck["radii"][f, j],
                            mpu, errs.get((first, float(gt[f]))))
    still = ~varying
    still_c, still_r = np.zeros((S, 3)), np.zeros(S)
    still_c[si], still_r[si] = checked[0]["centers"][0], checked[0]["radii"][0]
    return SphereSet(names=names, n_frames=F, still=still, still_centers=still_c,
                     still_radii=still_r, moving_index=mi,
                     moving_centers=checked[1]["centers"], moving_radii=checked[1]["radii"])


class _Sphere:
    """One sphere prim found by :func:`_find_spheres`: what might vary (its own radius,
    xformOps or visibility, or an ancestor's transform or visibility) and its padding."""

    __slots__ = ("prim", "path", "parent", "authored", "radius", "padding", "r_vary",
                 "x_vary", "v_vary", "shape", "pre", "skin")

    def copy(self):
        c = _Sphere()
        for k in self.__slots__:
            setattr(c, k, getattr(self, k))
        return c


class _Parent:
    """What the spheres under one parent prim share (computed once per parent)."""

    __slots__ = ("prim", "x_vary", "v_vary", "skel_root", "invisible")

    def __init__(self, prim, vary_memo, vis_memo):
        from pxr import UsdSkel

        self.prim = prim
        self.x_vary = _xform_might_vary(prim, vary_memo)
        self.v_vary = _vis_might_vary(prim, vis_memo)
        root = None if prim.IsPseudoRoot() else UsdSkel.Root.Find(prim)
        self.skel_root = root if root else None
        self.invisible = None  # at the first time, filled by _visible_once


def _find_spheres(stage, roots, skip_prims, warn, own=()) -> list:
    """Enabled sphere prims in traversal order (:class:`_Sphere`): not skinned, or skinned
    by a Skeleton not in ``own`` and asked for (see :func:`read_sphere_set`).

    One ``Usd.PrimRange`` over the stage; subtrees outside every root (and not above
    one) and subtrees of ``skip_prims`` are pruned. What spheres share with their
    siblings (ancestors' animation and visibility, the SkelRoot) is looked up once per
    parent; a sphere's own attributes are asked about only when authored.
    """
    from pxr import Usd, UsdGeom

    from .settings import OBSTACLE_ENABLED, OBSTACLE_PADDING, obstacle_settings

    skip = [str(s) for s in skip_prims]
    roots = [str(r) for r in roots] if roots else []
    inside = [r.rstrip("/") + "/" for r in roots]
    sphere_type = UsdGeom.Sphere
    Xformable = UsdGeom.Xformable
    out, skin_caches, parents, vary_memo, vis_memo = [], {}, {}, {}, {}
    ignored = []    # (path, type) of the shapes that are not spheres (and not the character's)
    it = iter(Usd.PrimRange.Stage(stage, _predicate()))
    for prim in it:
        if skip or roots:
            path = str(prim.GetPath())
            if any(path == s or path.startswith(s + "/") for s in skip):
                it.PruneChildren()
                continue
            if roots and not any(path == r or path.startswith(i) for r, i in zip(roots, inside)):
                if not any(i.startswith(path + "/") for i in inside):
                    it.PruneChildren()  # neither inside a root nor above one
                continue
        shape = _shape_kind(prim)
        if shape is not None or not prim.IsA(sphere_type):
            # a box, capsule or cylinder is an obstacle when asked for (under --obstacles,
            # or usdlattice:enabled authored true: a stage's floors, walls and set dressing
            # are often boxes the body stands on or beside); one not asked for, a cone (or,
            # under --obstacles, a mesh) a TD may take for an obstacle is said once below,
            # so the character passing through it is no surprise (not where disabled)
            kind = shape or _ignored_kind(prim, bool(roots))
            if kind is None:
                continue
            on = obstacle_settings(prim)[0] \
                if OBSTACLE_ENABLED in prim.GetAuthoredPropertyNames() else None
            if shape is None or not (roots or on):
                if on is not False and \
                        not _in_character(prim, parents, vary_memo, vis_memo, skin_caches):
                    ignored.append((str(prim.GetPath()), kind))
                continue
        path = str(prim.GetPath())
        parent = _parent_of(prim, parents, vary_memo, vis_memo)
        skin = None
        q, cache = _skinning(prim, skin_caches, parent.skel_root) \
            if parent.skel_root is not None else (None, None)
        if q is not None:
            skin = _skinned_by(prim, q, cache)
            asked = bool(roots) or (OBSTACLE_ENABLED in prim.GetAuthoredPropertyNames()
                                    and obstacle_settings(prim)[0])
            mine = skin is not None and str(skin[2].GetPath()) in own
            if skin is None or mine or not asked:
                if shape is None and not mine:
                    # (a character's boxes and cylinders are its parts: not said)
                    warn(f"{path}: skinned by a skeleton (part of a character), not an "
                         "obstacle; author usdlattice:enabled = true on it (or name it "
                         "under --obstacles) for one that moves with its skeleton")
                continue
        authored = prim.GetAuthoredPropertyNames()
        if OBSTACLE_ENABLED in authored or OBSTACLE_PADDING in authored:
            enabled, padding = obstacle_settings(prim)
            if not enabled:
                continue
        else:
            padding = 0.0  # nothing authored: the defaults (enabled, no padding)
        sp = _Sphere()
        sp.prim, sp.path, sp.parent, sp.authored, sp.padding = prim, path, parent, authored, padding
        # not authored: the schema's fallback (radius 1, no ops, inherited), which is still
        sp.radius = prim.GetAttribute("radius") if "radius" in authored else None
        sp.r_vary = sp.radius is not None and sp.radius.ValueMightBeTimeVarying()
        sp.x_vary = parent.x_vary or ("xformOpOrder" in authored and
                                      Xformable(prim).TransformMightBeTimeVarying())
        sp.v_vary = parent.v_vary or ("visibility" in authored and
                                      prim.GetAttribute("visibility").ValueMightBeTimeVarying())
        sp.shape, sp.pre, sp.skin = shape, None, skin
        if skin is not None:
            sp.x_vary = True        # it moves with its skeleton
        if shape is not None:
            sp.radius, sp.r_vary = None, False     # its spheres' radii are in ``pre``
        out.append(sp)
    if ignored:
        kinds = sorted({k for _, k in ignored})
        optin = sorted({k for _, k in ignored if k in SHAPE_TYPES.values()})
        how = (f"; a {'/'.join(optin)} is one under --obstacles or with "
               "usdlattice:enabled = true authored on it") if optin else \
            ": stand spheres in for them to avoid them"
        warn(f"{len(ignored)} {'/'.join(kinds)} prim(s) "
             f"{'under --obstacles ' if roots else ''}are not obstacles (the first: "
             f"{ignored[0][0]}, a {ignored[0][1]}); the body is not kept out of them{how}")
    return out


#: Closed shapes other than spheres a TD may take for obstacles (prim type names; the
#: ``_1`` types are USD 24's with a top and bottom radius).
SOLID_TYPES = {"Cone": "Cone"}
#: Shapes read as obstacles, covered by spheres (usd/cover.py): prim type name -> kind
#: (the ``_1`` types are USD 24's, with a top and a bottom radius).
SHAPE_TYPES = {"Cube": "Cube", "Capsule": "Capsule", "Capsule_1": "Capsule",
               "Cylinder": "Cylinder", "Cylinder_1": "Cylinder"}


def _shape_kind(prim):
    """``"Cube"``, ``"Capsule"`` or ``"Cylinder"`` for a shape read as obstacle spheres,
    else None."""
    return SHAPE_TYPES.get(str(prim.GetTypeName()))


def _shape_dims(sp, tc, t, warn) -> dict:
    """A shape's dimensions at ``tc`` (stage units; the schema's fallbacks where not
    authored), checked: a one-line :class:`ObstacleError` for a size, radius or height
    that is not a positive finite number (a capsule's height may be 0)."""
    prim, kind = sp.prim, sp.shape

    def get(name):
        a = prim.GetAttribute(name)
        if a and a.ValueMightBeTimeVarying():
            warn(f"{sp.path}: its {name} is animated; the {kind} is read at its size at "
                 f"time {t:g} for the whole clip")
        return a.Get(tc) if a else None

    def number(name, value, zero_ok=False):
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = float("nan")
        if not (math.isfinite(v) and (v > 0 or (zero_ok and v == 0))):
            raise ObstacleError(f"{sp.path}: {kind} {name} {value!r} at time {t:g} must be a "
                                "positive finite number; fix it or leave the shape out with "
                                "--obstacles")
        return v

    if kind == "Cube":
        return {"size": number("size", get("size"))}
    names = prim.GetPropertyNames()
    if "radiusTop" in names or "radiusBottom" in names:     # Capsule_1, Cylinder_1
        r = max(number("radiusTop", get("radiusTop")), number("radiusBottom", get("radiusBottom")))
    else:
        r = number("radius", get("radius"))
    axis = str(get("axis") or "Z")
    return {"radius": r, "height": number("height", get("height"), kind == "Capsule"),
            "axis": {"X": 0, "Y": 1, "Z": 2}.get(axis, 2)}


def _expand_shapes(found, t0, mpu, warn) -> list:
    """Each shape of ``found`` replaced by the spheres that cover it (:mod:`.cover`), built
    at the first time ``t0`` from its dimensions and its transform's scale along each of its
    axes: each sphere is the shape's prim with ``pre``, the row-vector matrix that takes a
    unit sphere at its origin to that sphere in the prim's own frame (its radius over the
    scale, its centre). A shape whose transform USD cannot compute, or whose scale is
    degenerate, stays one entry: the sphere checks then say what is wrong with it."""
    from pxr import Usd, UsdGeom

    from .cover import shape_cover

    if not any(sp.shape is not None for sp in found):
        return found
    tc = Usd.TimeCode(t0)
    xc = UsdGeom.XformCache(tc)
    out, covered = [], []
    for sp in found:
        if sp.shape is None:
            out.append(sp)
            continue
        dims = _shape_dims(sp, tc, t0, warn)
        try:
            M = np.array(xc.GetLocalToWorldTransform(sp.prim), np.float64).reshape(4, 4)
        except Exception:  # noqa: BLE001 - Tf.ErrorException: said by the checks
            out.append(sp)
            continue
        scale = np.linalg.norm(M[:3, :3], axis=1)     # each local axis's length in the world
        if not (np.all(np.isfinite(scale)) and scale.min() > 1e-12 * max(scale.max(), 1e-300)):
            out.append(sp)
            continue
        centers, radii, beyond = shape_cover(sp.shape, dims, scale)
        covered.append((sp.path, sp.shape, len(radii), beyond))
        for c, r in zip(centers, radii):
            e = sp.copy()
            pre = np.eye(4)
            pre[:3, :3] = np.diag(r / scale)
            pre[3, :3] = c / scale
            e.pre = pre
            out.append(e)
    if covered:
        kinds = "/".join(sorted({k for _, k, _, _ in covered}))
        far = max(covered, key=lambda c: c[3])
        warn(f"{len(covered)} {kinds} prim(s) read as {sum(c[2] for c in covered)} covering "
             f"spheres: the body keeps up to {far[3] * mpu * 100:.1f} cm farther from them "
             f"than from their surfaces (the most: {far[0]}), and their penetration is the "
             "spheres'")
    return out


def _pre(found, ids, M: np.ndarray) -> np.ndarray:
    """``M`` (..., len(ids), 4, 4) with each shape sphere's ``pre`` applied (``pre @ M``)."""
    k = [i for i, s in enumerate(ids.tolist()) if found[s].pre is not None]
    if k:
        P = np.stack([found[s].pre for s in ids[k].tolist()])
        M = M.copy()
        M[..., k, :, :] = P @ M[..., k, :, :]
    return M


def _ignored_kind(prim, mesh_too: bool):
    """The type name of a shape that is no obstacle here although a TD may take it for
    one: a cube, capsule, cylinder or cone; with ``mesh_too`` (inside ``--obstacles``),
    also a mesh. ``None`` for anything else."""
    name = str(prim.GetTypeName())
    if name in SOLID_TYPES:
        return SOLID_TYPES[name]
    return "Mesh" if mesh_too and name == "Mesh" else None


def _parent_of(prim, parents, vary_memo, vis_memo) -> "_Parent":
    """What ``prim`` shares with its siblings (:class:`_Parent`), made once per parent."""
    pkey = prim.GetPath().GetParentPath()
    parent = parents.get(pkey)
    if parent is None:
        parent = parents[pkey] = _Parent(prim.GetParent(), vary_memo, vis_memo)
    return parent


def _in_character(prim, parents, vary_memo, vis_memo, skin_caches) -> bool:
    """Whether ``prim`` is skinned by a skeleton of its SkelRoot (part of a character)."""
    parent = _parent_of(prim, parents, vary_memo, vis_memo)
    return parent.skel_root is not None and _is_skinned(prim, skin_caches, parent.skel_root)


def _world_matrices(xc, found, ids, t, errs, failed=None) -> np.ndarray:
    """``(len(ids),4,4)`` local-to-world matrices from one ``XformCache`` (at time ``t``);
    a sphere USD cannot compute is NaN and its error goes to ``errs[(sphere, t)]``."""
    from pxr import Gf, Vt

    mats = []
    for s in ids.tolist():
        try:
            mats.append(xc.GetLocalToWorldTransform(found[s].prim))
        except Exception as exc:  # noqa: BLE001 - Tf.ErrorException: e.g. a bad xformOpOrder
            errs[(s, t)] = ("transform", exc)
            if failed is not None:
                failed.add(s)
            mats.append(Gf.Matrix4d(float("nan")))
    if not mats:
        return np.zeros((0, 4, 4))
    return np.array(Vt.Matrix4dArray(mats), dtype=np.float64).reshape(-1, 4, 4)


def _radii(found, ids, tc, t, errs) -> np.ndarray:
    """Radius (stage units) of spheres ``ids`` at ``tc``; see :func:`_radius_value`."""
    out = np.empty(len(ids))
    for k, s in enumerate(ids.tolist()):
        attr = found[s].radius
        out[k] = 1.0 if attr is None else _radius_value(attr.Get(tc), s, t, errs)
    return out


def _radius_value(r, s, t, errs) -> float:
    """An authored radius as a float (the schema's 1 when none); NaN where it is not a
    number (the value goes to ``errs[(s, t)]``)."""
    try:
        return 1.0 if r is None else float(r)
    except (TypeError, ValueError):
        errs[(s, t)] = ("radius", r)
        return float("nan")


def _visible_once(found, ids, tc) -> np.ndarray:
    """Computed visibility of spheres ``ids`` at ``tc``, as ``UsdGeomImageable::ComputeVisibility``
    (invisible if the prim or an ancestor says so), each parent's computed once."""
    from pxr import UsdGeom

    inv = UsdGeom.Tokens.invisible
    out = np.ones(len(ids), bool)
    for k, s in enumerate(ids.tolist()):
        sp = found[s]
        if "visibility" in sp.authored and sp.prim.GetAttribute("visibility").Get(tc) == inv:
            out[k] = False
            continue
        p = sp.parent
        if p.invisible is None:
            p.invisible = (not p.prim.IsPseudoRoot() and
                           UsdGeom.Imageable(p.prim).ComputeVisibility(tc) == inv)
        out[k] = not p.invisible
    return out


# failure kinds of one sample, in the order they are checked
_OK, _R_TYPE, _R_VALUE, _TX_ERROR, _TX_NONFINITE, _TX_DEGENERATE, _FAR_OUT = range(7)


def _check_samples(idx, gt, M, R, V, pad, mpu, errs) -> dict:
    """Check and convert ``(n,k)`` samples of the spheres ``idx`` at times ``gt``.

    Returns ``kind`` (n,k) (``_OK`` or the first check failed), ``first_bad`` (k,) (first
    failing sample per sphere, n if none), ``warn`` (k,) (a non-uniform scale met before
    or at the first failure), ``centers`` (n,k,3) and ``radii`` (n,k) in meters.
    """
    n, k = R.shape
    rtype, txe = np.zeros((n, k), bool), np.zeros((n, k), bool)
    if errs:
        col = {int(s): j for j, s in enumerate(idx.tolist())}
        row = {float(t): f for f, t in enumerate(gt.tolist())}
        for (s, t), (what, _) in errs.items():
            j, f = col.get(s), row.get(t)
            if j is not None and f is not None:
                (rtype if what == "radius" else txe)[f, j] = True
    # radius 0 is a sphere not there at that time (one growing in, say); below 0, NaN or
    # inf is an error
    rv = ~rtype & (~np.isfinite(R) | (R < 0))
    kind = np.zeros((n, k), np.int8)
    kind[txe] = _TX_ERROR
    kind[rv] = _R_VALUE
    kind[rtype] = _R_TYPE
    fill = kind == _OK
    fin = np.isfinite(M).all(axis=(2, 3))
    kind[fill & ~fin] = _TX_NONFINITE
    fill &= fin
    smin, smax = _scale_ranges(np.where(fill[..., None, None], M, 0.0)[..., :3, :3])
    deg = fill & (smin <= 1e-12 * np.maximum(smax, 1e-300))
    kind[deg] = _TX_DEGENERATE
    fill &= ~deg
    nonuni = fill & ((smax - smin) > 1e-6 * smax)
    with np.errstate(over="ignore", invalid="ignore"):
        C = M[..., 3, :3] * mpu
        rad = np.where(V & (R > 0), R * smax * mpu + pad, 0.0)
        cmax = np.abs(C).max(axis=-1)
    far = fill & (~(np.isfinite(cmax) & np.isfinite(rad)) | (cmax > _FAR) | (rad > _FAR))
    kind[far] = _FAR_OUT
    bad = kind != _OK
    first_bad = np.where(bad.any(axis=0), bad.argmax(axis=0), n)
    upto = np.arange(n)[:, None] <= first_bad[None, :]
    return {"kind": kind, "first_bad": first_bad, "warn": (nonuni & upto).any(axis=0),
            "centers": C, "radii": rad}


def _sample_error(path, t, kind, r, c, rad, mpu, err) -> ObstacleError:
    """The error of one failed sample (``kind`` as :func:`_check_samples`)."""
    if kind == _R_TYPE:
        return ObstacleError(f"{path}: sphere radius {err[1]!r} at time {t:g} is not a number; "
                             "fix the radius or leave the sphere out with --obstacles")
    if kind == _R_VALUE:
        return ObstacleError(f"{path}: sphere radius {r:g} at time {t:g} must be zero (not "
                             "there) or a positive finite number; fix the radius or leave the "
                             "sphere out with --obstacles")
    if kind == _TX_ERROR:
        return ObstacleError(f"{path}: USD cannot compute the sphere's transform at time "
                             f"{t:g} ({_squash(_tf_detail(err[1]))}); fix its xformOps or "
                             "leave the sphere out with --obstacles")
    if kind == _TX_NONFINITE:
        return ObstacleError(f"{path}: non-finite (NaN or inf) transform at time {t:g}; fix "
                             "its xformOps or leave the sphere out with --obstacles")
    if kind == _TX_DEGENERATE:
        return ObstacleError(f"{path}: degenerate (zero) scale at time {t:g}; fix its "
                             "xformOps or leave the sphere out with --obstacles")
    return ObstacleError(f"{path}: the sphere at time {t:g} is {rad:.3g} m wide at "
                         f"{np.abs(c).max():.3g} m from the origin (metersPerUnit {mpu:g}); "
                         "check metersPerUnit, the radius and the xformOps")


def _scale_ranges(A: np.ndarray):
    """:func:`_scale_range` of every ``(...,3,3)`` matrix at once (the same arithmetic)."""
    shape = A.shape[:-2]
    A = A.reshape(-1, 3, 3)
    r0, r1, r2 = A[:, 0], A[:, 1], A[:, 2]

    def dot(u, v):
        return u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1] + u[:, 2] * v[:, 2]

    d = np.stack([dot(r0, r0), dot(r1, r1), dot(r2, r2)], axis=1)
    top = d.max(axis=1) if len(d) else np.zeros(0)
    off = np.maximum(np.maximum(np.abs(dot(r0, r1)), np.abs(dot(r0, r2))), np.abs(dot(r1, r2)))
    uni = (top > 0) & (off <= 1e-12 * top) & (d.min(axis=1) >= top * (1 - 1e-12)) \
        if len(d) else np.zeros(0, bool)
    smin = np.sqrt(np.where(uni, top, 0.0))
    smax = smin.copy()
    rest = np.flatnonzero(~uni)
    if rest.size:
        sv = np.linalg.svd(A[rest], compute_uv=False)
        smin[rest], smax[rest] = sv.min(axis=1), sv.max(axis=1)
    return smin.reshape(shape), smax.reshape(shape)


def _scale_range(A: np.ndarray):
    """Smallest and largest singular value of a ``(3,3)`` matrix.

    A rotation times a uniform scale (``A Aᵀ = s² I`` to 1e-12, the common case) is
    answered without an SVD.
    """
    r0, r1, r2 = A.tolist()  # plain floats: far cheaper than NumPy on 3x3

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    d = (dot(r0, r0), dot(r1, r1), dot(r2, r2))
    top = max(d)
    off = max(abs(dot(r0, r1)), abs(dot(r0, r2)), abs(dot(r1, r2)))
    if top > 0 and off <= 1e-12 * top and min(d) >= top * (1 - 1e-12):
        s = math.sqrt(top)
        return s, s
    sv = np.linalg.svd(A, compute_uv=False)
    return float(sv.min()), float(sv.max())


def _skinning(prim, caches: dict, root=None):
    """``(SkinningQuery, UsdSkel.Cache)`` of a gprim UsdSkel skins (moves with a skeleton),
    as UsdSkel's own skinning query says, else ``(None, None)`` (``root``: the prim's
    SkelRoot when already known; ``caches``: SkelRoot path -> its populated cache)."""
    from pxr import UsdSkel

    root = root or UsdSkel.Root.Find(prim)
    if not root:
        return None, None
    key = str(root.GetPrim().GetPath())
    if key not in caches:
        cache = UsdSkel.Cache()
        cache.Populate(root, _predicate())
        caches[key] = cache
    q = caches[key].GetSkinningQuery(prim)
    return (q, caches[key]) if q and q.HasJointInfluences() else (None, None)


def _is_skinned(prim, caches: dict, root=None) -> bool:
    """A gprim UsdSkel skins (:func:`_skinning`)."""
    return _skinning(prim, caches, root)[0] is not None


def _skinned_by(prim, q, cache):
    """``(SkinningQuery, SkelQuery, Skeleton prim)`` of a rigidly skinned ``prim`` (a prop
    bound to joints, moving with them; ``q, cache``: its :func:`_skinning`), else None."""
    from pxr import UsdSkel

    skel = UsdSkel.BindingAPI(prim).GetInheritedSkeleton()
    if not q.IsRigidlyDeformed() or not skel:
        return None
    skel_q = cache.GetSkelQuery(skel)
    return (q, skel_q, skel.GetPrim()) if skel_q else None


def _xform_might_vary(prim, memo=None) -> bool:
    """The prim's or an ancestor's transform may vary in time (``memo``: path -> answer)."""
    from pxr import UsdGeom

    def own(p):
        x = UsdGeom.Xformable(p)
        return bool(x and x.TransformMightBeTimeVarying())

    return _up_the_tree(prim, own, {} if memo is None else memo)


def _vis_might_vary(prim, memo=None) -> bool:
    """The prim's or an ancestor's visibility may vary in time (``memo``: path -> answer)."""
    from pxr import UsdGeom

    def own(p):
        img = UsdGeom.Imageable(p)
        a = img.GetVisibilityAttr() if img else None
        return bool(a and a.ValueMightBeTimeVarying())

    return _up_the_tree(prim, own, {} if memo is None else memo)


def _up_the_tree(prim, own, memo) -> bool:
    """``own(p)`` for the prim or any ancestor below the pseudo-root, memoised by path."""
    chain = []
    p = prim
    ans = False
    while p and not p.IsPseudoRoot():
        key = p.GetPath()
        if key in memo:
            ans = memo[key]
            break
        if own(p):
            ans = True
            break
        chain.append(key)
        p = p.GetParent()
    if ans and p and not p.IsPseudoRoot():
        memo.setdefault(p.GetPath(), True)
    for key in chain:
        memo[key] = ans
    return ans


def read_capsule_obstacles(stage, info: StageInfo, times: np.ndarray, skel_paths, radius: float,
                           warn=None):
    """Another character's rigid bones as moving capsule obstacles.

    Returns
    -------
    capsules : (F,C,2,3) float
    names : list of str
    """
    from usdlattice.solve.body import rigid_bones

    segs, names = [], []
    found = {str(p.GetPath()): (p, a) for p, a in find_skeletons(stage)}
    for sp in skel_paths:
        if sp not in found:
            raise SkeletonError(f"--obstacle-skeleton {sp}: no such Skeleton; skeletons found: "
                                f"{', '.join(sorted(found)) or 'none'}")
        prim, anim = found[sp]
        W = _sample_world(stage, info, prim, times)
        P = W[:, :, 3, :3]
        parents = _parents(prim)
        bones, _ = rigid_bones(P, parents, W)
        for a, b in bones:
            segs.append(np.stack([P[:, a], P[:, b]], axis=1))
            names.append(f"{sp}:{a}-{b}")
    caps = np.stack(segs, axis=1) if segs else np.zeros((len(times), 0, 2, 3))
    return caps, names


class GroundMesh:
    """A ground given as a mesh: height along the up axis under horizontal points.

    Parameters
    ----------
    tris : (T,3,3) float
        World triangles, meters.
    up : int
    """

    def __init__(self, tris: np.ndarray, up: int):
        self.tris = tris
        self.up = up
        self.h_axes = [a for a in range(3) if a != up]
        self.min_height = float(tris[..., up].min())

    def height(self, X: np.ndarray) -> np.ndarray:
        """Highest ground height under each point (``min_height`` where no triangle is below).

        Parameters
        ----------
        X : (n,3) float

        Returns
        -------
        h : (n,) float
        """
        X = np.asarray(X, float).reshape(-1, 3)
        a0, a1 = self.h_axes
        T2 = self.tris[:, :, [a0, a1]]
        lo, hi = T2.min(axis=1), T2.max(axis=1)
        out = np.full(len(X), -np.inf)
        p = X[:, [a0, a1]]
        v0 = T2[:, 1] - T2[:, 0]
        v1 = T2[:, 2] - T2[:, 0]
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        ok = np.abs(den) > 1e-15
        for s in range(0, len(X), 1024):
            q = p[s:s + 1024]
            inbox = (q[:, None, 0] >= lo[None, :, 0] - 1e-9) & (q[:, None, 0] <= hi[None, :, 0] + 1e-9) \
                & (q[:, None, 1] >= lo[None, :, 1] - 1e-9) & (q[:, None, 1] <= hi[None, :, 1] + 1e-9) \
                & ok[None, :]
            ii, tt = np.nonzero(inbox)
            if ii.size == 0:
                continue
            d = q[ii] - T2[tt, 0]
            u = (d[:, 0] * v1[tt, 1] - v1[tt, 0] * d[:, 1]) / den[tt]
            v = (v0[tt, 0] * d[:, 1] - d[:, 0] * v0[tt, 1]) / den[tt]
            hit = (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9)
            z = self.tris[tt, 0, self.up] + u * (self.tris[tt, 1, self.up] - self.tris[tt, 0, self.up]) \
                + v * (self.tris[tt, 2, self.up] - self.tris[tt, 0, self.up])
            z = np.where(hit, z, -np.inf)
            np.maximum.at(out, s + ii, z)
        return np.where(np.isfinite(out), out, self.min_height)


def read_ground(stage, info: StageInfo, path: str, times) -> GroundMesh:
    """The ``--ground`` mesh, triangulated in world space (meters) at the first sample time."""
    from pxr import Sdf, Usd, UsdGeom

    from usdlattice.errors import SettingsError

    prim = stage.GetPrimAtPath(path) if Sdf.Path.IsValidPathString(path) else None
    if not prim or not prim.IsValid():
        raise SettingsError(f"--ground {path}: no such prim on the stage")
    if not prim.IsA(UsdGeom.Mesh):
        raise SettingsError(f"--ground {path}: is a {prim.GetTypeName() or 'typeless prim'}, "
                            "not a UsdGeom.Mesh")
    tc = Usd.TimeCode(float(times[0]) if len(times) else Usd.TimeCode.Default())
    mesh = UsdGeom.Mesh(prim)
    pts = np.array(mesh.GetPointsAttr().Get(tc) or [], float).reshape(-1, 3)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get(tc) or [], int)
    idx = np.array(mesh.GetFaceVertexIndicesAttr().Get(tc) or [], int)
    if len(pts) < 3 or counts.size == 0 or counts.sum() != idx.size or \
            (idx.size and (idx.min() < 0 or idx.max() >= len(pts))) or not np.all(np.isfinite(pts)):
        raise SettingsError(f"--ground {path}: the mesh has no valid faces")
    M = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc), float)
    W = (np.c_[pts, np.ones(len(pts))] @ M)[:, :3] * info.meters_per_unit
    tris = []
    start = 0
    for n in counts:
        face = idx[start:start + n]
        for k in range(1, n - 1):
            tris.append([face[0], face[k], face[k + 1]])
        start += n
    if not tris:
        raise SettingsError(f"--ground {path}: the mesh has no triangles")
    return GroundMesh(W[np.array(tris)], info.up)
