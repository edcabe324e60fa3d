"""Build small UsdSkel test stages in temporary folders, and read them back independently.

Everything here writes only where it is told (``tmp_path``); the shared data is only read.

A :class:`Clip` is one skeleton's baked animation in Skeleton joint order, in stage units.
Stages are assembled from small functions on a ``Usd.Stage`` (``new_stage``,
``add_skeleton``, ``add_animation``, ``bind``, ``add_xform``, ``add_sphere``) so a test
can put each piece where the case it checks needs it (animation outside the SkelRoot,
in a referenced layer with an offset, inside an instance, ...).

Reference values (:func:`usd_joint_world`) come straight from UsdSkel, not from
usdlattice, so tests can check usdlattice's reading and writing against USD itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

#: Real test data (read-only), ``../shared/data`` relative to the repository root.
SHARED = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data").resolve()


def shared(*parts) -> Path:
    return SHARED.joinpath(*parts)


def need_shared(*parts):
    """``pytest.mark.skipif`` unless ``../shared/data/<parts>`` exists."""
    import pytest

    p = shared(*parts)
    return pytest.mark.skipif(not p.exists(),
                              reason=f"real test data {p} not found (../shared/data relative "
                                     "to the repository root)")


# --------------------------------------------------------------------------- math
def axis_quat(axis, angle) -> np.ndarray:
    """(w, x, y, z) rotation of ``angle`` radians about ``axis``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    h = 0.5 * angle
    return np.array([math.cos(h), *(math.sin(h) * axis)])


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product (column convention: ``a * b`` applies ``b`` first), broadcasting."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def quat_from_matrix(R) -> np.ndarray:
    from usdlattice.solve.pose import matrix_to_quat

    return matrix_to_quat(np.asarray(R, float))


def local_matrices(t, q, s) -> np.ndarray:
    """Row-vector local matrices (scale, rotate, translate) as UsdSkel composes them."""
    from usdlattice.solve.pose import compose

    return compose(np.asarray(t, float), np.asarray(q, float), np.asarray(s, float))


#: Column-convention rotation taking a Y-up frame to a Z-up one (+90 degrees about X):
#: (x, y, z) -> (x, -z, y).
Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# --------------------------------------------------------------------------- clips
@dataclass
class Clip:
    """Baked animation of one skeleton (Skeleton joint order, stage units).

    Attributes
    ----------
    joints : list of str
    parents : (J,) int
    rest : (J,4,4) float
        Local rest transforms (row-vector).
    times : (F,) float
    t, q, s : (F,J,3), (F,J,4 wxyz), (F,J,3)
    units : float
        Meters per stage unit.
    up : str
        ``"Y"`` or ``"Z"``.
    """

    joints: list
    parents: np.ndarray
    rest: np.ndarray
    times: np.ndarray
    t: np.ndarray
    q: np.ndarray
    s: np.ndarray
    units: float = 1.0
    up: str = "Y"

    @property
    def n_joints(self):
        return len(self.joints)

    def local(self) -> np.ndarray:
        return local_matrices(self.t, self.q, self.s)

    def skel_space(self) -> np.ndarray:
        """Joint transforms in skeleton space (stage units), ``(F,J,4,4)``."""
        L = self.local()
        W = np.empty_like(L)
        for j, p in enumerate(self.parents):
            W[:, j] = L[:, j] if p < 0 else L[:, j] @ W[:, p]
        return W

    def positions_m(self) -> np.ndarray:
        """Joint positions in skeleton space, meters, ``(F,J,3)``."""
        return self.skel_space()[:, :, 3, :3] * self.units


def joint_paths(parents, names=None):
    out = []
    for j, p in enumerate(parents):
        n = names[j] if names else f"j{j}"
        out.append(n if p < 0 else f"{out[p]}/{n}")
    return out


def figure(times=None, units=1.0, up="Y", swing=0.6) -> Clip:
    """A 1.7 m figure (11 joints, two arms, two legs) swinging its left arm forward.

    Joint 0 is the hips (root), 4 the left hand. Feet on height 0. Meters per unit ``units``.
    """
    names = ["hips", "chest", "head", "l_shoulder", "l_hand", "r_shoulder", "r_hand",
             "l_knee", "l_foot", "r_knee", "r_foot"]
    parents = np.array([-1, 0, 1, 1, 3, 1, 5, 0, 7, 0, 9], dtype=np.int64)
    U = np.array([0.0, 1.0, 0.0]) if up == "Y" else np.array([0.0, 0.0, 1.0])
    X = np.array([1.0, 0.0, 0.0])
    rest_t = np.stack([U * 0.9, U * 0.45, U * 0.3, X * 0.2 + U * 0.2, -U * 0.55,
                       -X * 0.2 + U * 0.2, -U * 0.55, X * 0.1 - U * 0.45, -U * 0.45,
                       -X * 0.1 - U * 0.45, -U * 0.45]) / units
    times = np.arange(12, dtype=float) if times is None else np.asarray(times, float)
    F, J = len(times), len(parents)
    t = np.repeat(rest_t[None], F, axis=0)
    q = np.zeros((F, J, 4))
    q[..., 0] = 1.0
    s = np.ones((F, J, 3))
    ph = (times - times[0]) / max(float(times[-1] - times[0]), 1e-9) * math.pi
    for f in range(F):
        q[f, 3] = axis_quat(X, -swing * math.sin(ph[f]))          # left arm swings forward
        q[f, 5] = axis_quat(X, 0.2 * math.sin(ph[f]))
        q[f, 1] = axis_quat(U, 0.1 * math.sin(ph[f]))
    rest = local_matrices(rest_t, np.tile([1.0, 0, 0, 0], (J, 1)), np.ones((J, 3)))
    return Clip(joints=joint_paths(parents, names), parents=parents, rest=rest, times=times,
                t=t, q=q, s=s, units=units, up=up)


def load_clip(path, skel_path=None) -> Clip:
    """The first (or the named) skeleton's animation of a stage, as a :class:`Clip`."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(path))
    skel = None
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Skeleton) and (skel_path is None or str(prim.GetPath()) == skel_path):
            skel = UsdSkel.Skeleton(prim)
            break
    q = UsdSkel.Cache().GetSkelQuery(skel)
    topo = q.GetTopology()
    joints = [str(j) for j in q.GetJointOrder()]
    parents = np.array([topo.GetParent(i) for i in range(len(joints))], dtype=np.int64)
    rest = np.array(skel.GetRestTransformsAttr().Get(), float).reshape(-1, 4, 4)
    times = np.array(q.GetAnimQuery().GetJointTransformTimeSamples(), float)
    from usdlattice.solve.pose import decompose

    L = np.stack([np.array(q.ComputeJointLocalTransforms(Usd.TimeCode(float(t))), float)
                  .reshape(-1, 4, 4) for t in times])
    tt, qq, ss = decompose(L)
    return Clip(joints=joints, parents=parents, rest=rest, times=times, t=tt, q=qq, s=ss,
                units=float(UsdGeom.GetStageMetersPerUnit(stage)),
                up=str(UsdGeom.GetStageUpAxis(stage)))


def convert_clip(clip: Clip, R=None, units=None, up=None, offset_m=(0.0, 0.0, 0.0)) -> Clip:
    """The same motion in other axes and units.

    ``R`` (3x3, column convention) rotates the whole character about the skeleton origin;
    ``offset_m`` then moves it (meters, new axes); ``units`` is the new meters per unit.
    """
    R = np.eye(3) if R is None else np.asarray(R, float)
    units = clip.units if units is None else float(units)
    k = clip.units / units
    t = clip.t * k
    q = clip.q.copy()
    rest = clip.rest.copy()
    rest[:, 3, :3] *= k
    qR = quat_from_matrix(R)
    off = np.asarray(offset_m, float) / units
    for j, p in enumerate(clip.parents):
        if p >= 0:
            continue
        t[:, j] = t[:, j] @ R.T + off
        q[:, j] = quat_mul(qR, q[:, j])
        Rrow = np.eye(4)
        Rrow[:3, :3] = R.T
        rest[j] = rest[j] @ Rrow
        rest[j, 3, :3] += off
    return replace(clip, t=t, q=q, rest=rest, units=units, up=up or clip.up)


def subset(clip: Clip, frames) -> Clip:
    frames = np.asarray(frames)
    return replace(clip, times=clip.times[frames], t=clip.t[frames], q=clip.q[frames],
                   s=clip.s[frames])


# --------------------------------------------------------------------------- stages
def new_stage(path, *, units=1.0, up="Y", tcps=24.0, fps=24.0, start=None, end=None,
              author_units=True):
    """A new stage file (saved by :func:`save`)."""
    from pxr import Usd, UsdGeom

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    stage = Usd.Stage.CreateNew(str(path))
    if author_units:
        UsdGeom.SetStageMetersPerUnit(stage, float(units))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up == "Y" else UsdGeom.Tokens.z)
    if tcps is not None:
        stage.SetTimeCodesPerSecond(float(tcps))
    if fps is not None:
        stage.SetFramesPerSecond(float(fps))
    if start is not None:
        stage.SetStartTimeCode(float(start))
    if end is not None:
        stage.SetEndTimeCode(float(end))
    return stage


def save(stage, default_prim=None):
    if default_prim:
        stage.SetDefaultPrim(stage.GetPrimAtPath(default_prim))
    stage.GetRootLayer().Save()
    return Path(stage.GetRootLayer().realPath)


def _gf_matrix(M):
    from pxr import Gf

    return Gf.Matrix4d(*[float(x) for x in np.asarray(M, float).ravel()])


def add_skelroot(stage, path):
    from pxr import UsdSkel

    return UsdSkel.Root.Define(stage, path).GetPrim()


def add_skeleton(stage, path, clip: Clip, rest=None):
    """A Skeleton with ``clip``'s joints, rest transforms and matching bind transforms."""
    from pxr import UsdSkel, Vt

    skel = UsdSkel.Skeleton.Define(stage, path)
    skel.CreateJointsAttr(Vt.TokenArray(clip.joints))
    rest = clip.rest if rest is None else rest
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([_gf_matrix(m) for m in rest]))
    W = []
    for j, p in enumerate(clip.parents):
        W.append(rest[j] if p < 0 else rest[j] @ W[p])
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([_gf_matrix(m) for m in W]))
    return skel.GetPrim()


def add_animation(stage, path, clip: Clip, order=None, times=None, attrs=None,
                  time_map=None, types=None):
    """A SkelAnimation with ``clip``'s samples.

    Parameters
    ----------
    order : list of int, optional
        Skeleton joint indices in the animation's order (a permutation or a subset).
    times : (F,) float, optional
        Time codes to author the samples at (default ``clip.times``).
    attrs : iterable of str, optional
        Which of translations/rotations/scales to author.
    types : dict, optional
        ``{"rotations": "quatd[]"...}``: author with other value types (not schema types).
    """
    from pxr import Gf, Sdf, Usd, UsdSkel, Vt

    anim = UsdSkel.Animation.Define(stage, path)
    order = list(range(clip.n_joints)) if order is None else list(order)
    anim.CreateJointsAttr(Vt.TokenArray([clip.joints[i] for i in order]))
    attrs = set(attrs or ("translations", "rotations", "scales"))
    times = clip.times if times is None else np.asarray(times, float)
    ta, ra, sa = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    for f, t in enumerate(times):
        tc = Usd.TimeCode(float(t))
        if "translations" in attrs:
            ta.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(clip.t[f][order], np.float32)), tc)
        if "rotations" in attrs:
            ra.Set(Vt.QuatfArray([Gf.Quatf(float(w), Gf.Vec3f(float(x), float(y), float(z)))
                                  for w, x, y, z in clip.q[f][order]]), tc)
        if "scales" in attrs:
            sa.Set(Vt.Vec3hArray.FromNumpy(np.ascontiguousarray(clip.s[f][order], np.float16)), tc)
    for name in ("translations", "rotations", "scales"):
        if name not in attrs:
            anim.GetPrim().RemoveProperty(name)
    return anim.GetPrim()


def bind(stage, prim_path, anim_path):
    """Author ``skel:animationSource`` on ``prim_path`` (a Skeleton or a SkelRoot)."""
    from pxr import Sdf, UsdSkel

    prim = stage.GetPrimAtPath(prim_path)
    UsdSkel.BindingAPI.Apply(prim).CreateAnimationSourceRel().SetTargets([Sdf.Path(anim_path)])
    return prim


def _set(attr_or_op, value, convert):
    from pxr import Usd

    if isinstance(value, dict):
        for t, v in value.items():
            attr_or_op.Set(convert(v), Usd.TimeCode(float(t)))
    else:
        attr_or_op.Set(convert(value))


def apply_ops(prim, ops):
    """Author an xformOp stack on ``prim``.

    ``ops``: list of ``(kind, value)``; kind in translate, scale, rotateX/Y/Z (degrees),
    rotateXYZ, orient (wxyz), transform (4x4 row-vector); value a constant or ``{time: v}``.
    """
    from pxr import Gf, UsdGeom

    x = UsdGeom.Xformable(prim)
    v3d = lambda v: Gf.Vec3d(*map(float, v))  # noqa: E731
    v3f = lambda v: Gf.Vec3f(*map(float, v))  # noqa: E731
    for kind, value in ops:
        if kind == "translate":
            _set(x.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble), value, v3d)
        elif kind == "scale":
            _set(x.AddScaleOp(), value, v3f)
        elif kind in ("rotateX", "rotateY", "rotateZ"):
            op = {"rotateX": x.AddRotateXOp, "rotateY": x.AddRotateYOp,
                  "rotateZ": x.AddRotateZOp}[kind]()
            _set(op, value, float)
        elif kind == "rotateXYZ":
            _set(x.AddRotateXYZOp(), value, v3f)
        elif kind == "orient":
            _set(x.AddOrientOp(), value,
                 lambda q: Gf.Quatf(float(q[0]), Gf.Vec3f(*map(float, q[1:]))))
        elif kind == "transform":
            _set(x.AddTransformOp(), value, _gf_matrix)
        else:
            raise ValueError(kind)
    return prim


def add_xform(stage, path, ops=()):
    from pxr import UsdGeom

    return apply_ops(UsdGeom.Xform.Define(stage, path).GetPrim(), ops)


def add_sphere(stage, path, center=(0.0, 0.0, 0.0), radius=1.0, ops=None, visibility=None):
    """A UsdGeom.Sphere; ``center``/``radius`` constants or ``{time: value}``; ``ops`` replaces
    the default single translate op; ``visibility`` ``{time: "inherited"|"invisible"}``."""
    from pxr import UsdGeom

    s = UsdGeom.Sphere.Define(stage, path)
    _set(s.CreateRadiusAttr(), radius, float)
    apply_ops(s.GetPrim(), ops if ops is not None else [("translate", center)])
    if visibility is not None:
        a = s.CreateVisibilityAttr()
        _set(a, visibility, str)
    return s.GetPrim()


def character(stage, clip: Clip, root="/Character", skel="Skel", anim=None, bind_on="skel",
              order=None, times=None):
    """SkelRoot + Skeleton + SkelAnimation (default ``ROOT/SKEL/Anim``), bound."""
    add_skelroot(stage, root)
    sp = f"{root}/{skel}"
    add_skeleton(stage, sp, clip)
    ap = anim or f"{sp}/Anim"
    add_animation(stage, ap, clip, order=order, times=times)
    bind(stage, sp if bind_on == "skel" else root, ap)
    return sp, ap


def figure_stage(path, clip=None, *, sphere=True, sphere_radius_m=0.15, **kw):
    """A one-character stage with a sphere in the swinging hand's path. Returns
    ``(path, clip, skeleton path, animation path)``."""
    clip = clip or figure(units=kw.get("units", 1.0), up=kw.get("up", "Y"))
    stage = new_stage(path, units=clip.units, up=clip.up, start=float(clip.times[0]),
                      end=float(clip.times[-1]), **{k: v for k, v in kw.items()
                                                    if k not in ("units", "up")})
    sp, ap = character(stage, clip)
    if sphere:
        add_sphere(stage, "/Obstacles/S0", center=hand_sphere_center(clip),
                   radius=sphere_radius_m / clip.units)
    return save(stage, "/Character"), clip, sp, ap


def hand_sphere_center(clip: Clip, joint=4, ahead_m=0.12) -> np.ndarray:
    """Stage-unit centre of a sphere the hand (joint 4) crosses mid-clip (skeleton space)."""
    P = clip.skel_space()[:, :, 3, :3]
    f = int(np.argmax(np.linalg.norm(P[:, joint] - P[0, joint], axis=-1)))
    fwd = np.array([0.0, 0.0, 1.0]) if clip.up == "Y" else np.array([0.0, -1.0, 0.0])
    return P[f, joint] + fwd * ahead_m / clip.units


# --------------------------------------------------------------------------- reading back
def usd_joint_world(stage_or_path, skel_path, times=None):
    """Joint world transforms straight from UsdSkel, ``(F,J,4,4)`` in stage units.

    Uses skeleton-space joint transforms times the Skeleton prim's local-to-world
    (correct for instance proxies too). ``times`` default: the animation's samples.
    """
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(stage_or_path)) if isinstance(stage_or_path, (str, Path)) \
        else stage_or_path
    prim = stage.GetPrimAtPath(skel_path)
    cache = UsdSkel.Cache()
    root = UsdSkel.Root.Find(prim)
    pred = Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)
    if root:
        cache.Populate(root, pred)
    q = cache.GetSkelQuery(UsdSkel.Skeleton(prim))
    if times is None:
        times = q.GetAnimQuery().GetJointTransformTimeSamples()
    out = []
    for t in times:
        tc = Usd.TimeCode(float(t))
        S = np.array(q.ComputeJointSkelTransforms(tc), float).reshape(-1, 4, 4)
        M = np.array(UsdGeom.XformCache(tc).GetLocalToWorldTransform(prim), float)
        out.append(S @ M)
    return np.stack(out), np.array(list(times), float)


def usd_positions_m(stage_path, skel_path, times=None):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(stage_path))
    W, times = usd_joint_world(stage, skel_path, times)
    return W[:, :, 3, :3] * float(UsdGeom.GetStageMetersPerUnit(stage)), times


def anim_samples(layer_path, anim_path):
    """``{attr: {time: ndarray}}`` authored in one layer (no composition)."""
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(layer_path))
    out = {}
    for name in ("translations", "rotations", "scales"):
        ap = Sdf.Path(anim_path).AppendProperty(name)
        d = {}
        for t in layer.ListTimeSamplesForPath(ap):
            v = layer.QueryTimeSample(ap, t)
            if name == "rotations":
                d[t] = np.array([[x.GetReal(), *x.GetImaginary()] for x in v], float)
            else:
                d[t] = np.array(v, float)
        out[name] = d
    return out


def validation_errors(stage_or_path):
    """``set`` of (validator, error name, message) of USD's own validators that are errors."""
    from pxr import Usd, UsdValidation

    stage = Usd.Stage.Open(str(stage_or_path)) if isinstance(stage_or_path, (str, Path)) \
        else stage_or_path
    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    out = set()
    for e in ctx.Validate(stage):
        if e.GetType() != UsdValidation.ValidationErrorType.Error:
            continue
        v = e.GetValidator()
        out.add((v.GetMetadata().name if v else "", e.GetName(), e.GetMessage()))
    return out


def instanced_animation_stage(path):
    """A character (Skeleton and SkelAnimation) inside an instanceable prim ``/World/Inst``,
    its prototype the class ``/Proto``; saved, returns the path."""
    clip = figure()
    stage = new_stage(path)
    stage.CreateClassPrim("/Proto")
    add_skelroot(stage, "/Proto/Character")
    add_skeleton(stage, "/Proto/Character/Skel", clip)
    add_animation(stage, "/Proto/Character/Anim", clip)
    bind(stage, "/Proto/Character/Skel", "/Proto/Character/Anim")
    inst = stage.DefinePrim("/World/Inst")
    inst.GetInherits().AddInherit("/Proto")
    inst.SetInstanceable(True)
    return save(stage)


def instanced_skeletons_stage(path, clip, offsets):
    """Skeletons instanced from one prototype (``/Proto/Skel``), animations outside.

    For each ``(name, dx)`` of ``offsets``: a SkelRoot ``/World/<name>`` translated
    by ``dx`` along x, bound to its own ``/Anims/<name>``, with an instanceable
    ``/World/<name>/Body`` inheriting ``/Proto``. Returns the stage, unsaved.
    """
    stage = new_stage(path)
    stage.CreateClassPrim("/Proto")
    add_skeleton(stage, "/Proto/Skel", clip)
    for name, dx in offsets:
        root = add_skelroot(stage, f"/World/{name}")
        apply_ops(root, [("translate", (dx, 0, 0))])
        add_animation(stage, f"/Anims/{name}", clip)
        bind(stage, f"/World/{name}", f"/Anims/{name}")
        body = stage.DefinePrim(f"/World/{name}/Body")
        body.GetInherits().AddInherit("/Proto")
        body.SetInstanceable(True)
    return stage
