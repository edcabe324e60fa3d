"""Small helpers for tests: generated UsdSkel stages, file digests, the shared data path.

Everything here writes only into the folder it is given (``tmp_path``); nothing
touches the shared data.
"""
from __future__ import annotations

import hashlib
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Real test data (read-only), ``../shared/data`` relative to the repository root.
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SHOTS = SHARED / "shots"
MOTIONS = SHARED / "motions"

#: Fast, backend-independent options for the pipeline in tests.
FAST = ["--solver", "igl", "--method", "paper", "--quiet"]


def have_shared() -> bool:
    return (SHOTS / "walk_still_sphere.usda").is_file() and \
        (MOTIONS / "bandai_walk.usda").is_file()


def requires_shared():
    """``pytest.mark.skipif`` for tests that need ``../shared/data``."""
    import pytest

    return pytest.mark.skipif(not have_shared(),
                              reason=f"real test data not found at {SHARED.resolve()} "
                                     "(../shared/data relative to the repository root)")


# --------------------------------------------------------------------------- files
def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def digests(paths) -> dict:
    """sha256 of each file (``None`` for a missing file)."""
    out = {}
    for p in paths:
        p = Path(p)
        out[str(p)] = sha256(p) if p.is_file() else None
    return out


def tree_digests(folder) -> dict:
    """sha256 of every file under ``folder``, keyed by relative path."""
    folder = Path(folder)
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): sha256(p) for p in sorted(folder.rglob("*"))
            if p.is_file()}


def temp_leftovers(folder) -> list:
    """Temporary files (``*.tmp*``) left anywhere under ``folder``."""
    folder = Path(folder)
    if not folder.exists():
        return []
    return sorted(str(p) for p in folder.rglob("*") if ".tmp" in p.name)


def copy_shot(dest: Path, shot="walk_still_sphere.usda", motion="bandai_walk.usda") -> Path:
    """Copy a real shot and its motion sublayer to ``dest``, keeping ``../motions/`` paths.

    Returns the path of the copied shot; its sublayer is ``dest/motions/<motion>``.
    Copies are made writable (the shared files are read-only).
    """
    (dest / "shots").mkdir(parents=True, exist_ok=True)
    (dest / "motions").mkdir(parents=True, exist_ok=True)
    s = dest / "shots" / shot
    m = dest / "motions" / motion
    shutil.copyfile(SHOTS / shot, s)
    shutil.copyfile(MOTIONS / motion, m)
    os.chmod(s, 0o644)
    os.chmod(m, 0o644)
    return s


def reduce_motion_text(text: str, keep: int = 10, start: int = 0) -> str:
    """A .usda motion with only ``keep`` time samples per attribute, from the ``start``-th.

    Works on the line layout of the shared motions (one ``time: [...]`` line per sample
    inside ``name.timeSamples = { ... }``).
    """
    out, inside, n = [], False, 0
    for line in text.splitlines(keepends=True):
        s = line.strip()
        if s.endswith(".timeSamples = {"):
            inside, n = True, 0
            out.append(line)
            continue
        if inside:
            if s == "}":
                inside = False
                out.append(line)
                continue
            n += 1
            if not (start < n <= start + keep):
                continue
        out.append(line)
    return "".join(out)


# --------------------------------------------------------------------------- generated stages
@dataclass
class Character:
    """A generated skeleton with its baked animation (stage units).

    Attributes
    ----------
    joints : list of str
        Joint paths in Skeleton order (``"j0"``, ``"j0/j1"``, ...).
    parents : (J,) int
    rest : (J,3) float
        Local rest translations.
    times : (F,) float
    translations, rotations, scales : (F,J,3), (F,J,4 wxyz), (F,J,3)
        Local components in Skeleton order.
    """

    joints: list
    parents: np.ndarray
    rest: np.ndarray
    times: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    extra: dict = field(default_factory=dict)


def _axis_quat(axis, angle):
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    h = 0.5 * angle
    return np.array([math.cos(h), *(math.sin(h) * axis)])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _joint_paths(parents):
    names = []
    for j, p in enumerate(parents):
        names.append(f"j{j}" if p < 0 else f"{names[p]}/j{j}")
    return names


def stick_figure(times=None, units=1.0, up="Y", walk=0.0) -> Character:
    """A 1.65 m seven-joint figure (hips, chest, head, shoulder, hand, knee, foot) swinging its arm.

    ``units`` is meters per stage unit; ``walk`` the forward travel in meters per time code.
    """
    # 0 hips (root), 1 chest, 2 head, 3 shoulder, 4 hand, 5 knee, 6 foot
    parents = np.array([-1, 0, 1, 1, 3, 0, 5], dtype=np.int64)
    up_v = np.array([0.0, 1.0, 0.0]) if up == "Y" else np.array([0.0, 0.0, 1.0])
    side = np.array([1.0, 0.0, 0.0])
    fwd = np.array([0.0, 0.0, 1.0]) if up == "Y" else np.array([0.0, 1.0, 0.0])
    rest_m = np.stack([up_v * 0.9, up_v * 0.45, up_v * 0.3, side * 0.2 + up_v * 0.2 + fwd * 0.1,
                       -up_v * 0.55, -up_v * 0.45 + fwd * 0.15, -up_v * 0.45 - fwd * 0.15])
    times = np.arange(6, dtype=float) if times is None else np.asarray(times, dtype=float)
    F, J = len(times), len(parents)
    rest = rest_m / units
    tr = np.repeat(rest[None], F, axis=0)
    tr[:, 0] = rest[0] + (walk / units) * (times - times[0])[:, None] * fwd
    ro = np.zeros((F, J, 4))
    ro[..., 0] = 1.0
    for f, t in enumerate(times):
        ro[f, 3] = _axis_quat(side, 0.4 * math.sin(t))
    sc = np.ones((F, J, 3))
    return Character(joints=_joint_paths(parents), parents=parents, rest=rest, times=times,
                     translations=tr, rotations=ro, scales=sc)


def random_character(rng: np.random.Generator, n_joints: int, times, units=1.0, up="Y",
                     parents=None) -> Character:
    """A random joint tree with rigid bones of 0.1-0.4 m and small random joint rotations."""
    if parents is None:
        parents = np.array([-1] + [int(rng.integers(0, j)) for j in range(1, n_joints)])
    parents = np.asarray(parents, dtype=np.int64)
    J = len(parents)
    up_v = np.array([0.0, 1.0, 0.0]) if up == "Y" else np.array([0.0, 0.0, 1.0])
    rest_m = np.empty((J, 3))
    for j in range(J):
        if parents[j] < 0:
            rest_m[j] = up_v * 1.0
        else:
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            rest_m[j] = d * rng.uniform(0.1, 0.4)
    times = np.asarray(times, dtype=float)
    F = len(times)
    rest = rest_m / units
    tr = np.repeat(rest[None], F, axis=0)
    ro = np.zeros((F, J, 4))
    axes = rng.normal(size=(J, 3))
    amp = rng.uniform(0.0, 0.6, size=J)
    phase = rng.uniform(0, 2 * math.pi, size=J)
    for f, t in enumerate(times):
        for j in range(J):
            ro[f, j] = _axis_quat(axes[j], amp[j] * math.sin(t + phase[j]))
    sc = np.ones((F, J, 3))
    return Character(joints=_joint_paths(parents), parents=parents, rest=rest, times=times,
                     translations=tr, rotations=ro, scales=sc)


def _matrix(t, q=(1.0, 0.0, 0.0, 0.0)):
    from pxr import Gf

    m = Gf.Matrix4d(1.0)
    m.SetRotateOnly(Gf.Quatd(float(q[0]), Gf.Vec3d(*map(float, q[1:]))))
    m.SetTranslateOnly(Gf.Vec3d(*map(float, t)))
    return m


def write_stage(path, ch: Character, *, units=1.0, up="Y", spheres=(), anim_order=None,
                bind=True, anim_path="/Character/Skel/Anim", skel_path="/Character/Skel",
                time_code_overrides=None) -> Path:
    """Author a .usda stage with one SkelRoot, Skeleton, SkelAnimation and sphere obstacles.

    Parameters
    ----------
    spheres : iterable of dict
        ``{"path": "/Obstacles/S0", "center": (x,y,z), "radius": r}`` in stage units; optional
        ``"scale": (sx,sy,sz)``, ``"centers": {time: (x,y,z)}`` (animated), ``"radii": {...}``.
    anim_order : list of int, optional
        Skeleton joint indices in the animation's order (a permutation or a subset).
    bind : bool
        Author ``skel:animationSource`` on the Skeleton.
    time_code_overrides : dict, optional
        ``{"translations": {time: array}, ...}`` raw arrays to author instead of the generated
        ones (to make broken data).
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    path = Path(path)
    if path.exists():
        path.unlink()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, float(units))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up == "Y" else UsdGeom.Tokens.z)
    times = ch.times
    stage.SetStartTimeCode(float(times[0]))
    stage.SetEndTimeCode(float(times[-1]))
    stage.SetTimeCodesPerSecond(24.0)
    stage.SetFramesPerSecond(24.0)
    root_path = Sdf.Path(skel_path).GetParentPath()
    root = UsdSkel.Root.Define(stage, root_path)
    stage.SetDefaultPrim(root.GetPrim())
    skel = UsdSkel.Skeleton.Define(stage, skel_path)
    J = len(ch.joints)
    skel.CreateJointsAttr(Vt.TokenArray(ch.joints))
    rest_local = [_matrix(ch.rest[j]) for j in range(J)]
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray(rest_local))
    # bind transforms: world rest matrices
    world = []
    for j in range(J):
        m = rest_local[j]
        if ch.parents[j] >= 0:
            m = m * world[ch.parents[j]]
        world.append(m)
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray(world))
    anim = UsdSkel.Animation.Define(stage, anim_path)
    order = list(range(J)) if anim_order is None else list(anim_order)
    anim.CreateJointsAttr(Vt.TokenArray([ch.joints[i] for i in order]))
    ta, ra, sa = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    over = time_code_overrides or {}
    for f, t in enumerate(times):
        tc = Usd.TimeCode(float(t))
        tv = over.get("translations", {}).get(float(t))
        rv = over.get("rotations", {}).get(float(t))
        sv = over.get("scales", {}).get(float(t))
        if tv is None:
            tv = ch.translations[f][order]
        if rv is None:
            rv = ch.rotations[f][order]
        if sv is None:
            sv = ch.scales[f][order]
        ta.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, v)) for v in tv]), tc)
        ra.Set(Vt.QuatfArray([Gf.Quatf(float(q[0]), Gf.Vec3f(*map(float, q[1:]))) for q in rv]),
               tc)
        sa.Set(Vt.Vec3hArray([Gf.Vec3h(*map(float, v)) for v in sv]), tc)
    if bind:
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
            [Sdf.Path(anim_path)])
    for sp in spheres:
        s = UsdGeom.Sphere.Define(stage, sp["path"])
        if "radii" in sp:
            for t, r in sp["radii"].items():
                s.CreateRadiusAttr().Set(float(r), Usd.TimeCode(float(t)))
        else:
            s.CreateRadiusAttr().Set(float(sp.get("radius", 1.0)))
        x = UsdGeom.Xformable(s)
        op = x.AddTranslateOp()
        if "centers" in sp:
            for t, c in sp["centers"].items():
                op.Set(Gf.Vec3d(*map(float, c)), Usd.TimeCode(float(t)))
        else:
            op.Set(Gf.Vec3d(*map(float, sp.get("center", (0, 0, 0)))))
        if "scale" in sp:
            x.AddScaleOp().Set(Gf.Vec3f(*map(float, sp["scale"])))
    stage.GetRootLayer().Save()
    return path


def default_sphere(ch: Character, units=1.0, radius_m=0.25, joint=4, frame=None):
    """A sphere touching the path of ``joint`` (the hand of :func:`stick_figure`)."""
    P = world_positions(ch)
    f = len(ch.times) // 2 if frame is None else frame
    c = P[f, joint] + np.array([0.0, 0.0, 0.1 / units])
    return {"path": "/Obstacles/S0", "center": tuple(c), "radius": radius_m / units}


def world_positions(ch: Character) -> np.ndarray:
    """Joint world positions (stage units) of a generated character, ``(F,J,3)``."""
    from usdlattice.solve.pose import compose

    F, J = ch.translations.shape[:2]
    L = compose(ch.translations, ch.rotations, ch.scales)
    W = np.empty_like(L)
    for j in range(J):
        p = ch.parents[j]
        W[:, j] = L[:, j] if p < 0 else L[:, j] @ W[:, p]
    return W[:, :, 3, :3]


def read_world(stage_path, skeleton="/Character/Skel"):
    """World joint positions (meters) and parents of a skeleton, read back through usdlattice."""
    from usdlattice.usd import read

    stage = read.open_stage(str(stage_path))
    info = read.stage_info(stage, str(stage_path))
    sel = read.select_skeletons(stage, str(stage_path), [skeleton])
    sd = read.read_skeleton(stage, info, *sel[0])
    return sd.motion.positions, sd.motion.parents, sd.motion.times


# --------------------------------------------------------------------------- running the CLI
@dataclass
class Result:
    code: int
    out: str
    err: str

    @property
    def err_lines(self):
        return [ln for ln in self.err.splitlines() if ln.strip()]

    @property
    def errors(self):
        return [ln for ln in self.err_lines if ln.startswith("usdlattice: error:")]


def run_cli(capsys, argv) -> Result:
    """Run ``usdlattice.cli.main(argv)`` in-process; argparse exits become codes."""
    from usdlattice.cli import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse usage errors, --help
        code = exc.code if isinstance(exc.code, int) else 1
    cap = capsys.readouterr()
    return Result(code=code, out=cap.out, err=cap.err)


def assert_shared_shot_bounds(sk: dict):
    """The default method's bounds on a shared shot, from one skeleton's report entry: it
    penetrated (> 5 cm) and now clears to 1 cm, feet slide at most 1 cm, idle frames move
    at most 5 mm on average, mean acceleration at most 1.25x, bones keep their lengths."""
    m = sk["metrics"]
    assert sk["penetration_m"]["before"]["max"] > 0.05
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    assert m["foot_slip_m"]["max"] <= 0.01
    assert m["idle_displacement_m"]["mean"] <= 0.005
    assert m["acceleration_ratio"] <= 1.25
    assert m["bone_length_change"]["max_relative"] < 1e-4


def sublayered_shot(path, base, offset=None, start_end=None):
    """A new root layer at ``path`` that sublayers ``base`` (with ``Sdf.LayerOffset``
    ``offset``, if given) and repeats its stage metadata (``start_end`` replaces its start
    and end time codes); an over authored on it is stronger than ``base``. Returns
    ``path``."""
    from pxr import Sdf

    layer = Sdf.Layer.CreateNew(str(path))
    src = Sdf.Layer.FindOrOpen(str(base))
    for key in ("metersPerUnit", "upAxis", "timeCodesPerSecond", "framesPerSecond",
                "startTimeCode", "endTimeCode", "defaultPrim"):
        if src.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src.pseudoRoot.GetInfo(key))
    if start_end is not None:
        layer.startTimeCode, layer.endTimeCode = map(float, start_end)
    layer.subLayerPaths.append(str(base))
    if offset is not None:
        layer.subLayerOffsets[0] = offset
    layer.Save()
    return path
