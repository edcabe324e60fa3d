"""Read stage: open a USD stage and turn its skeletons into arrays.

The obstacles are read by :mod:`usdlattice.usd.scene`. All arrays are in meters,
in the stage's axes.
"""
from __future__ import annotations

import contextlib
import os
import re
import tempfile
from dataclasses import dataclass, field

import numpy as np

from usdlattice.errors import AnimationError, SkeletonError, StageError
from usdlattice.types import Motion


@dataclass
class StageInfo:
    """Stage-level metadata that every written layer repeats."""

    path: str
    meters_per_unit: float
    up_axis: str
    up: int
    tcps: float
    fps: float
    start: float | None
    end: float | None
    default_prim: str
    layer_ids: list = field(default_factory=list)

    @property
    def frame_step(self) -> float:
        """Time codes per frame: ``tcps / fps`` (``fps`` unauthored or unusable: one)."""
        fps = self.fps if np.isfinite(self.fps) and self.fps > 0 else self.tcps
        return self.tcps / fps


@dataclass
class AnimSource:
    """What the writer needs to author an override for one SkelAnimation.

    Attributes
    ----------
    path : str
        Composed prim path of the SkelAnimation.
    joints : list of str
        The animation's own joint order.
    anim_to_skel : (A,) int
        Skeleton joint index of each animation joint (-1 when the skeleton lacks it).
    translations, rotations, scales : (F,A,3), (F,A,4), (F,A,3) float
        Local components per sample time, in stage units; rotations as (w, x, y, z).
    type_names : dict
        USD value type name of each attribute (e.g. ``"float3[]"``).
    """

    path: str
    joints: list
    anim_to_skel: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    type_names: dict


@dataclass
class SkeletonData:
    """One animated skeleton as read from the stage."""

    motion: Motion
    anim: AnimSource
    rest_local: np.ndarray  # (J,4,4) stage units
    meters_per_unit: float
    settings_prim: object = None  # the Skeleton Usd.Prim (for authored settings)
    instance_proxy: bool = False


@contextlib.contextmanager
def captured_diagnostics(sink: list):
    """Redirect the process's stderr (fd 2) while USD runs, keep its lines in ``sink``.

    Python's own ``sys.stderr`` (our warnings, the progress bar) keeps going to the
    real stderr while fd 2 is captured. Nested uses are fine.
    """
    import io
    import sys

    try:
        fd = os.dup(2)
    except OSError:  # pragma: no cover - no fd 2
        yield
        return
    py_err = sys.stderr
    try:
        swap = py_err is not None and py_err.fileno() == 2
    except (AttributeError, OSError, ValueError):  # capsys, closed or fd-less streams
        swap = False
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        if py_err is not None:
            try:
                py_err.flush()
            except (OSError, ValueError):
                pass
        os.dup2(tmp.fileno(), 2)
        wrapper = None
        if swap:
            wrapper = io.TextIOWrapper(os.fdopen(fd, "wb", closefd=False),
                                       encoding=getattr(py_err, "encoding", None) or "utf-8",
                                       errors="backslashreplace", line_buffering=True)
            sys.stderr = wrapper
        try:
            yield
        finally:
            if wrapper is not None:
                if sys.stderr is wrapper:
                    sys.stderr = py_err
                try:
                    wrapper.close()  # later writes through a stale reference fail loudly
                except (OSError, ValueError):
                    pass
            os.dup2(fd, 2)
            os.close(fd)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
            sink.extend(line for line in text.splitlines() if line.strip())


def _first_diag(diags, fallback):
    for line in diags:
        line = line.strip()
        if line and not line.startswith("----"):
            return _squash(line)
    return fallback


def preload() -> None:
    """Import the pxr modules the readers use (``import usdlattice`` has registered the
    schema plugin already, so the schema registry sees it); see :func:`usdlattice.apply.preload`."""
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt  # noqa: F401


def source_files(stage) -> list:
    """Every file the stage reads, as real paths: its used layers, and the layers of any
    value clips (and their manifests), which USD opens only when a value is asked for, so
    ``GetUsedLayers`` right after opening leaves them out.

    Parameters
    ----------
    stage : Usd.Stage

    Returns
    -------
    list of str
        In a stable order, without duplicates.
    """
    from pxr import Usd

    out = [lyr.realPath for lyr in stage.GetUsedLayers() if lyr.realPath]
    it = Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate))
    for prim in it:
        if not (prim.HasAuthoredMetadata("clips") or prim.HasAuthoredMetadata("clipSets")):
            continue
        api = Usd.ClipsAPI(prim)
        for name, info in api.GetClips().items():
            paths = list(api.ComputeClipAssetPaths(name))
            man = info.get("manifestAssetPath")
            if man is not None:
                paths.append(man)
            out += [a.resolvedPath for a in paths if getattr(a, "resolvedPath", "")]
    seen = set()
    return [x for x in out if not (x in seen or seen.add(x))]


def open_stage(path: str, diagnostics: list | None = None):
    """Open a stage read-only, turning USD failures into :class:`StageError`.

    Parameters
    ----------
    path : str
        .usda, .usdc or .usdz file.
    diagnostics : list, optional
        Receives USD's own warning and error lines.

    Returns
    -------
    Usd.Stage
    """
    from pxr import Sdf, Tf, Usd

    diags = [] if diagnostics is None else diagnostics
    if not os.path.exists(path):
        raise StageError(f"{path}: no such file; check the path")
    if os.path.isdir(path):
        raise StageError(f"{path}: is a directory, not a USD file")
    if not os.access(path, os.R_OK):
        raise StageError(f"{path}: cannot read the file (permission denied); check its "
                         "permissions")
    try:
        with open(path, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise StageError(f"{path}: cannot read the file ({exc.strerror or exc}); check its "
                         "permissions") from None
    try:
        with captured_diagnostics(diags):
            layer = Sdf.Layer.FindOrOpen(path)
            if layer is None:
                raise StageError(f"{path}: not a readable USD layer; check it is a .usda, .usdc "
                                 "or .usdz file")
            stage = Usd.Stage.Open(layer, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise StageError(f"{path}: cannot open the stage ({_squash(_tf_detail(exc))}); check it "
                         "is a complete .usda, .usdc or .usdz file") from None
    if stage is None:
        raise StageError(f"{path}: cannot open the stage ({_first_diag(diags, 'unknown error')}); "
                         "check it is a complete .usda, .usdc or .usdz file")
    _check_composition(stage, path, diags)
    return stage


_USD_NS = re.compile(r"pxrInternal_v[0-9_]+?__pxrReserved__(?:_\w+?)?::")
_USD_WHERE = re.compile(r"(?:(?:Coding |Runtime |Fatal )?Error|Warning|Status)\s*:?\s*in\s+'?[^']*?'?"
                        r"\s+at line \d+\s+(?:in file|of)\s+\S+\s*(?::|--)\s*")
_USD_STAGE = re.compile(r"\s*\(instantiating stage on stage @[^@]*@ <0x[0-9a-fA-F]+>\)")


def _squash(text: str) -> str:
    """One short line from a USD diagnostic: no C++ namespaces, source locations or quotes."""
    text = " ".join(str(text).split())
    text = re.sub(r"parse error matching \S.*? at '", "parse error at '", text)
    text = _USD_NS.sub("", text)
    text = _USD_WHERE.sub("", text)
    text = _USD_STAGE.sub("", text)
    text = text.replace("; skipping.", "").strip().strip("'").strip()
    if text.endswith(".") and not text.endswith(".."):
        text = text[:-1]
    if len(text) > 400:
        text = text[:397] + "..."
    return text


def _check_composition(stage, path, diags):
    """Fail on missing, unreadable or cyclic sublayers / references."""
    from pxr import Sdf, Tf

    problems = []
    errs = stage.GetCompositionErrors() if hasattr(stage, "GetCompositionErrors") else []
    for err in errs:
        text = str(err)
        if "cycle" in text.lower():
            problems.append(f"a cyclic sublayer or reference ({_squash(text)})")
        else:
            problems.append(_squash(_shorten_sublayer_error(text, path)))
    for line in diags:
        low = line.lower()
        if "cycle" in low or "cyclic" in low:
            problems.append(f"a cyclic sublayer or reference ({_squash(line)})")
        elif "could not open" in low or "failed to open" in low or "unresolved" in low \
                or "could not resolve" in low or "could not load" in low:
            problems.append(_squash(line))
    root = stage.GetRootLayer()
    for sub in root.subLayerPaths:
        try:
            with captured_diagnostics(diags):
                found = Sdf.Layer.FindOrOpenRelativeToLayer(root, sub)
        except Tf.ErrorException as exc:
            problems.append(f"cannot read sublayer @{sub}@ ({_squash(_tf_detail(exc))})")
            continue
        if found is None:
            problems.append(f"missing sublayer @{sub}@")
    if not problems:
        problems.extend(_layer_time_problems(stage))
    if problems:
        raise StageError(f"{path}: composition failed: {problems[0].rstrip('.')}; fix the layer "
                         "or remove the arc")


def _layer_time_problems(stage) -> list:
    """Time metadata USD cannot map: non-finite or non-positive timeCodesPerSecond /
    framesPerSecond, non-finite start/end time codes, non-finite or zero sublayer offsets.

    USD composes these into layer offsets; a NaN there makes UsdSkel's time-sample queries
    spin forever (found by tests/test_fuzz.py), so they are refused before any query.
    """
    out = []
    for layer in stage.GetUsedLayers():
        name = os.path.basename(layer.realPath or layer.identifier)
        for field, has, get, positive in (
                ("timeCodesPerSecond", layer.HasTimeCodesPerSecond, "timeCodesPerSecond", True),
                ("framesPerSecond", layer.HasFramesPerSecond, "framesPerSecond", True),
                ("startTimeCode", layer.HasStartTimeCode, "startTimeCode", False),
                ("endTimeCode", layer.HasEndTimeCode, "endTimeCode", False)):
            if not has():
                continue
            v = float(getattr(layer, get))
            if not np.isfinite(v) or (positive and v <= 0):
                out.append(f"{field} {v:g} in @{name}@ is not a "
                           f"{'positive ' if positive else ''}finite number")
        for sub, off in zip(layer.subLayerPaths, layer.subLayerOffsets):
            if not (np.isfinite(off.offset) and np.isfinite(off.scale) and off.scale != 0):
                out.append(f"the offset of sublayer @{sub}@ in @{name}@ (offset {off.offset:g}, "
                           f"scale {off.scale:g}) is not usable")
    return out


def _shorten_sublayer_error(text: str, root_path: str) -> str:
    """``Could not load sublayer @X@ of layer @ROOT@ -- X:12:34: parse error ...`` →
    ``cannot load sublayer @X@ (line 12, column 34: parse error ...)``."""
    m = re.match(r"\s*Could not load sublayer @([^@]+)@ of layer @([^@]+)@(?: -- (.*))?$",
                 text.strip().replace("; skipping.", ""), re.S)
    if not m:
        return text
    sub, layer, detail = m.group(1), m.group(2), (m.group(3) or "").strip()
    out = f"cannot load sublayer @{sub}@"
    if os.path.realpath(layer) != os.path.realpath(root_path):
        out += f" of @{layer}@"
    detail = re.sub(re.escape(sub) + r":(\d+):(\d+):\s*", r"line \1, column \2: ", detail)
    detail = detail.replace("; skipping.", "").strip().rstrip(";").strip()
    if detail:
        out += f" ({detail})"
    else:
        out += " (missing or unreadable)"
    return out


def _tf_detail(exc) -> str:
    """The most telling line of a ``Tf.ErrorException``."""
    msg = [m.strip() for m in str(exc).strip().splitlines() if m.strip()]
    return next((m for m in msg if "Error" in m or "error" in m or "syntax" in m),
                msg[-1] if msg else "unknown error")


def stage_info(stage, path: str) -> StageInfo:
    """Units, axes and time metadata of the stage's root layer."""
    from pxr import UsdGeom

    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    if not (np.isfinite(mpu) and mpu > 0):
        raise StageError(f"{path}: metersPerUnit {mpu} is not a positive number; fix the "
                         "stage's metersPerUnit")
    up_axis = str(UsdGeom.GetStageUpAxis(stage))
    if up_axis not in ("Y", "Z"):
        raise StageError(f'{path}: upAxis "{up_axis}" is not "Y" or "Z"; fix the stage\'s upAxis')
    up = 2 if up_axis == "Z" else 1
    tcps = float(stage.GetTimeCodesPerSecond())
    if not (np.isfinite(tcps) and tcps > 0):
        raise StageError(f"{path}: timeCodesPerSecond {tcps:g} is not a positive number; fix "
                         "the stage's timeCodesPerSecond")
    root = stage.GetRootLayer()
    start = stage.GetStartTimeCode() if root.HasStartTimeCode() else None
    end = stage.GetEndTimeCode() if root.HasEndTimeCode() else None
    dp = stage.GetDefaultPrim()
    return StageInfo(path=path, meters_per_unit=mpu, up_axis=up_axis, up=up,
                     tcps=float(stage.GetTimeCodesPerSecond()),
                     fps=float(stage.GetFramesPerSecond()), start=start, end=end,
                     default_prim=(root.defaultPrim if root.HasDefaultPrim() else "") or
                     (dp.GetName() if dp else ""),
                     layer_ids=[lyr.identifier for lyr in stage.GetLayerStack(includeSessionLayers=False)])


def _predicate():
    from pxr import Usd

    return Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)


def find_skeletons(stage):
    """All Skeleton prims, with their bound SkelAnimation (or None).

    Returns
    -------
    list of (Usd.Prim skeleton, Usd.Prim or None animation)
    """
    from pxr import UsdSkel

    out = []
    for prim in stage.Traverse(_predicate()):
        if prim.IsA(UsdSkel.Skeleton):
            out.append((prim, _bound_animation(prim)))
    return out


def _bound_animation(skel_prim):
    from pxr import UsdSkel

    binding = UsdSkel.BindingAPI(skel_prim)
    anim = binding.GetInheritedAnimationSource()
    if not anim or not anim.IsValid():
        # skel:animationSource authored on an ancestor SkelRoot
        p = skel_prim.GetParent()
        while p and not p.IsPseudoRoot():
            rel = p.GetRelationship("skel:animationSource")
            if rel and rel.GetTargets():
                target = p.GetStage().GetPrimAtPath(rel.GetTargets()[0])
                if target and target.IsValid():
                    anim = target
                break
            p = p.GetParent()
    if anim and anim.IsValid() and anim.IsA(UsdSkel.Animation):
        return anim
    return None


def select_skeletons(stage, path: str, wanted=None, exclude=()):
    """The skeletons to deform.

    Parameters
    ----------
    wanted : list of str, optional
        Prim paths from ``--skeleton``; default every Skeleton with a bound animation.
    exclude : iterable of str
        Skeletons left out of the default selection (``--obstacle-skeleton``: obstacles,
        not deformed); naming one in ``wanted`` too is an error.

    Returns
    -------
    list of (Usd.Prim, Usd.Prim)
    """
    found = find_skeletons(stage)
    if not found:
        raise SkeletonError(f"{path}: no Skeleton prim on the stage; nothing to deform")
    names = ", ".join(str(p.GetPath()) for p, _ in found)
    exclude = {str(e) for e in (exclude or ())}
    if wanted:
        wanted = list(dict.fromkeys(str(w) for w in wanted))
        both = [w for w in wanted if w in exclude]
        if both:
            raise SkeletonError(f"{both[0]}: given both as --skeleton and --obstacle-skeleton; "
                                "a skeleton cannot avoid itself")
        sel = []
        for w in wanted:
            match = [(p, a) for p, a in found if str(p.GetPath()) == w]
            if not match:
                raise SkeletonError(f"--skeleton {w}: no such Skeleton; skeletons found: {names}")
            if match[0][1] is None:
                raise SkeletonError(f"--skeleton {w}: the Skeleton has no bound SkelAnimation "
                                    "(skel:animationSource)")
            sel.append(match[0])
    else:
        sel = [(p, a) for p, a in found if a is not None and str(p.GetPath()) not in exclude]
        if not sel:
            animated = [str(p.GetPath()) for p, a in found if a is not None]
            if animated:   # every animated skeleton was named an obstacle
                raise SkeletonError(
                    f"{path}: every animated Skeleton ({', '.join(animated)}) is named by "
                    "--obstacle-skeleton, so none is left to deform; name the other "
                    "characters there, not the one to deform")
            raise SkeletonError(f"{path}: no Skeleton has a bound SkelAnimation "
                                f"(skel:animationSource) to deform; skeletons found: {names}")
    # an override of a shared animation would move every skeleton bound to it, so check
    # against all skeletons on the stage, not only the selected ones
    by_anim = {}
    for p, a in found:
        if a is not None:
            by_anim.setdefault(str(a.GetPath()), []).append(str(p.GetPath()))
    for p, a in sel:
        skels = by_anim[str(a.GetPath())]
        if len(skels) > 1:
            raise SkeletonError(f"skeletons {' and '.join(skels)} share the SkelAnimation "
                                f"{a.GetPath()}; an override would move them all; give each "
                                "Skeleton its own SkelAnimation")
    return sel


def _matrices(arr) -> np.ndarray:
    return np.array(arr, dtype=np.float64).reshape(-1, 4, 4)


def _to_meters(M: np.ndarray, mpu: float) -> np.ndarray:
    out = np.array(M, dtype=np.float64, copy=True)
    out[..., 3, :3] *= mpu
    return out


def _check_finite(name, arr, where):
    arr = np.asarray(arr, dtype=np.float64)
    if arr.size and not np.all(np.isfinite(arr)):
        raise AnimationError(f"{where}: {name} contains NaN or inf; fix the animation data")


#: A key within this many time codes of a whole time code is on it.
GRID_TOL = 1e-4
#: Whole time codes nearer than this to a key are left to the key (time codes).
GRID_END_GAP = 0.25
#: A frame of at most this many time codes is drawn at whole time codes.
WHOLE_STEP_MAX = 1.5


def frame_times(keys: np.ndarray, step: float) -> np.ndarray:
    """The times a renderer draws over the keys (UsdSkel interpolates between them), from
    the first key to the last.

    Where a frame (``step`` time codes, ``timeCodesPerSecond / framesPerSecond``) is about
    one time code (under ``WHOLE_STEP_MAX``), the frames drawn are whole time codes, as
    DCCs and usdview step through them:

    * keys off whole time codes and no denser than them (those between the first and the
      last key at least a time code from their nearest neighbours, in the median: a 24
      fps layer in a 30 fps shot puts them 1.25 time codes apart, a half-frame layer
      offset one) give the whole time codes from the first key to the last, with those two
      keys. Between those samples USD interpolates the deformed frames; the source's keys
      between frames are not samples of the result;
    * keys on whole time codes, or denser than them (sub-frame samples for motion blur, a
      30 fps layer in a 24 fps shot, one sub-frame key), are kept, and each gap of at
      least one and a half frames gets the whole time codes inside it (a quarter of a
      time code or more from its keys): keys on twos at 30 time codes a second with
      framesPerSecond left at USD's 24 (1.25) get the odd time codes.

    Where a frame spans more time codes, every gap of at least one and a half frames is
    cut evenly into as many parts as it holds frames (rounded). A result's own samples
    give the same frames again.

    Parameters
    ----------
    keys : (K,) float
        Sorted, distinct time codes.
    step : float
        Time codes per frame.

    Returns
    -------
    (F,) float
        ``keys`` itself where they are whole time codes and no gap is wider than a frame.
    """
    keys = np.asarray(keys, dtype=np.float64)
    if keys.size < 2 or not (np.isfinite(step) and step > 0):
        return keys
    gaps = np.diff(keys)
    big = gaps >= 1.5 * step - 1e-6 * step
    whole = step < WHOLE_STEP_MAX

    def inside(a, b):   # the whole time codes between a and b, GRID_END_GAP or more away
        return np.arange(np.ceil(a + GRID_END_GAP), np.floor(b - GRID_END_GAP) + 1)

    if whole:
        off = np.abs(keys - np.round(keys)) > GRID_TOL
        # the keys off whole time codes between the first and the last: how near their
        # neighbours are says how dense the keys are (the whole time codes added below
        # only bring neighbours nearer, so a result reads as its source did)
        o = np.flatnonzero(off[1:-1]) + 1
        near = np.minimum(keys[o] - keys[o - 1], keys[o + 1] - keys[o])
        if off.any() and (o.size == 0 or float(np.median(near)) >= 1.0 - GRID_TOL):
            return np.concatenate([keys[:1], inside(keys[0], keys[-1]), keys[-1:]])
    if not big.any():
        return keys
    out = [keys[:1]]
    for a, g, b, cut in zip(keys[:-1], gaps, keys[1:], big):
        if cut:   # the whole time codes inside, or as many even parts as frames (rounded)
            n = int(np.floor(g / step + 0.5))
            out.append(inside(a, b) if whole else a + g * np.arange(1, max(n, 1)) / max(n, 1))
        out.append(np.array([b]))
    return np.concatenate(out)


def drawn_between(times: np.ndarray, step: float) -> np.ndarray:
    """The whole time codes a renderer draws between the frames :func:`frame_times` gave
    (keys denser than whole time codes and off them, kept as they are): those from the
    first frame to the last that are no frame (within ``GRID_TOL``); empty where a frame
    spans ``WHOLE_STEP_MAX`` time codes or more, or every whole time code is a frame.

    Parameters
    ----------
    times : (F,) float
        Sorted frames.
    step : float
        Time codes per frame.

    Returns
    -------
    (W,) float
    """
    times = np.asarray(times, dtype=np.float64)
    if times.size < 2 or not (np.isfinite(step) and 0 < step < WHOLE_STEP_MAX):
        return np.zeros(0)
    whole = np.arange(np.ceil(times[0] - GRID_TOL), np.floor(times[-1] + GRID_TOL) + 1)
    i = np.clip(np.searchsorted(times, whole), 1, times.size - 1)
    near = np.minimum(np.abs(times[i] - whole), np.abs(times[i - 1] - whole))
    return whole[near > GRID_TOL]


def read_skeleton(stage, info: StageInfo, skel_prim, anim_prim, progress=None,
                  warn=None) -> SkeletonData:
    """World-space motion of one skeleton at every sample time of its animation.

    Parameters
    ----------
    stage : Usd.Stage
    info : StageInfo
    skel_prim, anim_prim : Usd.Prim
    progress : callable, optional
        Called with the number of frames read so far.
    warn : callable, optional
        Receives one-line warnings (animation values off by more than their precision).

    Returns
    -------
    SkeletonData
    """
    from pxr import Usd, UsdGeom, UsdSkel

    spath = str(skel_prim.GetPath())
    apath = str(anim_prim.GetPath())
    skel = UsdSkel.Skeleton(skel_prim)
    cache, query = _skel_query(skel_prim)
    if anim_prim.IsInstanceProxy() or anim_prim.IsInPrototype():
        raise SkeletonError(
            f"{apath}: the SkelAnimation is inside an instance (instance proxy) and cannot take "
            "an override; make the instance editable (instanceable = false) or move the "
            "animation out of the instance")
    bound_q = query.GetAnimQuery()
    if not bound_q or bound_q.GetPrim().GetPath() != anim_prim.GetPath():
        got = str(bound_q.GetPrim().GetPath()) if bound_q else "none"
        raise SkeletonError(f"{spath}: UsdSkel binds the animation {got}, not {apath}; "
                            "check skel:animationSource on the Skeleton and its SkelRoot")
    topo = query.GetTopology()
    ok, why = topo.Validate()
    if not ok:
        raise SkeletonError(f"{spath}: invalid joint topology ({why})")
    joints = [str(j) for j in query.GetJointOrder()]
    J = len(joints)
    parents = np.array([topo.GetParent(i) for i in range(J)], dtype=np.int64)
    anim = UsdSkel.Animation(anim_prim)
    anim_joints = [str(j) for j in anim.GetJointsAttr().Get() or []]
    if not anim_joints:
        raise AnimationError(f"{apath}: the SkelAnimation has no joints")
    index = {j: i for i, j in enumerate(joints)}
    anim_to_skel = np.array([index.get(j, -1) for j in anim_joints], dtype=np.int64)
    if np.all(anim_to_skel < 0):
        raise AnimationError(f"{apath}: none of the animation's joints are in {spath}")

    tattr, rattr, sattr = anim.GetTranslationsAttr(), anim.GetRotationsAttr(), anim.GetScalesAttr()
    missing = [n for n, a in (("translations", tattr), ("rotations", rattr), ("scales", sattr))
               if not (a and a.HasValue())]
    if missing:
        # UsdSkel needs all three; without one it ignores the animation (rest pose)
        raise AnimationError(f"{apath}: the SkelAnimation has no {' or '.join(missing)}; UsdSkel "
                             "then ignores it and shows the rest pose; author translations, "
                             "rotations and scales")
    anim_query = cache.GetAnimQuery(anim)
    times = [float(t) for t in anim_query.GetJointTransformTimeSamples()]
    if not times:
        raise AnimationError(f"{apath}: the SkelAnimation has no time samples (a static pose: "
                             "its values are defaults); key it over the shot's frames to "
                             "deform it")
    keys = np.array(sorted(set(times)), dtype=np.float64)
    # the frames a renderer draws over the keys (UsdSkel interpolates between keys) are
    # read, deformed and written
    times = frame_times(keys, info.frame_step)
    F, A = len(times), len(anim_joints)

    mpu = info.meters_per_unit
    world = np.empty((F, J, 4, 4))
    skel_world = np.empty((F, 4, 4))
    tr = np.empty((F, A, 3))
    ro = np.empty((F, A, 4))
    sc = np.empty((F, A, 3))
    rest = _matrices(skel.GetRestTransformsAttr().Get() or [])
    if rest.shape[0] != J:
        raise SkeletonError(f"{spath}: restTransforms has {rest.shape[0]} entries for {J} joints")
    if not np.all(np.isfinite(rest)):
        j = joints[int(np.flatnonzero(~np.isfinite(rest).all(axis=(1, 2)))[0])]
        raise SkeletonError(f"{spath}: restTransforms contains NaN or inf (joint {j}); fix the "
                            "Skeleton's restTransforms")
    rest_t, rest_r, rest_s = _decompose_rest(rest)
    type_names = {n: (str(a.GetTypeName()) if a else "") for n, a in
                  (("translations", tattr), ("rotations", rattr), ("scales", sattr))}
    loose = None  # the worst mismatch beyond the types' precision (one warning)
    for f, t in enumerate(times):
        tc = Usd.TimeCode(t)
        vals = []
        for name, attr, width, rest_v in (("translations", tattr, 3, rest_t),
                                          ("rotations", rattr, 4, rest_r),
                                          ("scales", sattr, 3, rest_s)):
            v = attr.Get(tc) if attr and attr.HasValue() else None
            if v is None:
                arr = np.array([rest_v[i] if i >= 0 else _IDENT[width] for i in anim_to_skel])
            else:
                if width == 4:
                    # the Vt buffer holds (i, j, k, real) per quaternion: reorder to (w, x, y, z)
                    arr = np.array(v, dtype=np.float64).reshape(-1, 4)[:, [3, 0, 1, 2]] \
                        if len(v) else np.zeros((0, 4))
                else:
                    arr = np.array(v, dtype=np.float64).reshape(-1, 3)
                if arr.shape[0] != A:
                    raise AnimationError(
                        f"{apath}: {name} has {arr.shape[0]} entries at time {t:g} for {A} "
                        "joints; every array must match the animation's joints")
            _check_finite(name, arr, f"{apath} at time {t:g}")
            vals.append(arr)
        tr[f], ro[f], sc[f] = vals
        qn = np.linalg.norm(ro[f], axis=1)
        if np.any(qn < 1e-6):
            j = anim_joints[int(np.argmin(qn))]
            raise AnimationError(f"{apath}: zero or denormal rotation quaternion for joint {j} at "
                                 f"time {t:g}; fix the animation data")
        off = _check_anim_values(anim_query, tc, tr[f], ro[f], sc[f], apath, t, type_names)
        if off is not None and (loose is None or off.rel > loose[0].rel):
            loose = (off, t)
        xf = UsdGeom.XformCache(tc)
        # skeleton space times the Skeleton prim's own local-to-world: unlike
        # ComputeJointWorldTransforms this is also right for a Skeleton in an instance
        W = _matrices(query.ComputeJointSkelTransforms(tc))
        try:
            S = np.array(xf.GetLocalToWorldTransform(skel_prim), dtype=np.float64)
        except Exception as exc:  # noqa: BLE001 - Tf.ErrorException: e.g. a bad xformOpOrder
            raise AnimationError(f"{spath}: USD cannot compute the Skeleton's transform at time "
                                 f"{t:g} ({_squash(_tf_detail(exc))}); fix the xformOps of the "
                                 "Skeleton and its ancestors") from None
        if W.shape[0] != J:
            raise AnimationError(f"{apath}: could not compute the pose at time {t:g}")
        W = W @ S
        if not np.all(np.isfinite(W)) or not np.all(np.isfinite(S)):
            raise AnimationError(f"{spath}: non-finite (NaN or inf) joint or prim transforms at "
                                 f"time {t:g}; fix the Skeleton's restTransforms or the xformOps "
                                 "above it")
        world[f] = _to_meters(W, mpu)
        skel_world[f] = _to_meters(S, mpu)
        _check_pose(world[f], skel_world[f], joints, spath, t, mpu)
        if progress is not None:
            progress(f + 1)
    motion = Motion(skeleton=spath, animation=apath, times=times, joints=joints, parents=parents,
                    world=world, skel_world=skel_world, up=info.up, tcps=info.tcps)
    if loose is not None and warn is not None:
        off, t = loose
        qn = float(np.abs(np.linalg.norm(ro, axis=-1) - 1.0).max(initial=0.0))
        why = f"rotations are unit quaternions only to {qn:.2g}" if qn > off.tol / 4 else \
            "beyond the precision of their types"
        warn(f"{apath}: the animation values differ from UsdSkel's joint transforms by up to "
             f"{off.rel:.2g} of their size ({off.part} of joint {anim_joints[off.joint]} at "
             f"time {t:g}; their types allow {off.tol:.2g}: {why}); using UsdSkel's transforms")
    src = AnimSource(path=apath, joints=anim_joints, anim_to_skel=anim_to_skel, translations=tr,
                     rotations=ro, scales=sc, type_names=type_names)
    return SkeletonData(motion=motion, anim=src, rest_local=rest, meters_per_unit=mpu,
                        settings_prim=skel_prim,
                        instance_proxy=bool(anim_prim.IsInstanceProxy() or anim_prim.IsInPrototype()))


#: Joints farther than this from the origin (m) mean wrong units or broken data.
_FAR = 1.0e7


def _check_pose(world, skel_world, joints, spath, t, mpu):
    """Meters that make sense: finite, within ``_FAR`` of the origin, invertible joints."""
    where = f"{spath} at time {t:g}"
    if not (np.all(np.isfinite(world)) and np.all(np.isfinite(skel_world))):
        raise AnimationError(f"{where}: joint positions overflow in meters (metersPerUnit "
                             f"{mpu:g}); check the stage's metersPerUnit and the animation's "
                             "units")
    far = np.abs(world[:, 3, :3]).max(axis=-1) if world.size else np.zeros(0)
    if far.size and far.max() > _FAR:
        j = joints[int(np.argmax(far))]
        raise AnimationError(f"{where}: joint {j} is {far.max():.3g} m from the origin "
                             f"(metersPerUnit {mpu:g}); check the stage's metersPerUnit and the "
                             "animation's units")
    lin = world[:, :3, :3]
    size = np.abs(lin).max(axis=(1, 2))
    det = np.abs(np.linalg.det(lin)) if lin.size else np.zeros(0)
    bad = ~(det > 1e-12 * np.maximum(size, 1e-300) ** 3)
    if np.any(bad):
        j = joints[int(np.flatnonzero(bad)[0])]
        raise AnimationError(f"{where}: joint {j} has a zero (degenerate) scale; a joint "
                             "transform must be invertible; fix the animation's scales or the "
                             "restTransforms")
    d = abs(float(np.linalg.det(skel_world[:3, :3])))
    if not d > 1e-12 * max(float(np.abs(skel_world[:3, :3]).max()), 1e-300) ** 3:
        raise AnimationError(f"{where}: the Skeleton prim's transform has a zero scale; fix the "
                             "xformOps of the Skeleton and its ancestors")


_IDENT = {3: np.zeros(3), 4: np.array([1.0, 0, 0, 0])}
#: The USD value type of a Vt array class (for the messages).
_VT_TYPES = {"Vec3fArray": "float3[]", "Vec3dArray": "double3[]", "Vec3hArray": "half3[]",
             "QuatfArray": "quatf[]", "QuatdArray": "quatd[]", "QuathArray": "quath[]",
             "NoneType": "no value"}


def _check_anim_values(anim_query, tc, t, q, s, apath, time, type_names=None):
    """The components read must be what UsdSkel composes (else an override would differ).

    Within the precision of the authored types (:mod:`usdlattice.usd.precision`) returns
    None; a small mismatch beyond it (data precision) returns the
    :class:`~usdlattice.usd.precision.Mismatch` for one warning; a larger one is refused.
    """
    from usdlattice.solve.pose import compose

    from .precision import anim_mismatch

    L = _matrices(anim_query.ComputeJointLocalTransforms(tc))
    if L.shape[0] != t.shape[0]:
        # the values' own types (an attribute's declared type is the schema's, whatever
        # was authored)
        prim = anim_query.GetPrim()
        want = {"translations": "float3[]", "rotations": "quatf[]", "scales": "half3[]"}
        bad = []
        for n, w in want.items():
            v = prim.GetAttribute(n).Get(tc)
            got = _VT_TYPES.get(type(v).__name__, type(v).__name__)
            if got != w:
                bad.append(f"{n} {got}")
        raise AnimationError(f"{apath}: UsdSkel cannot compute the animation at time {time:g} "
                             f"({', '.join(bad) or 'its values'} where UsdSkel reads "
                             "translations float3[], rotations quatf[], scales half3[]); fix "
                             "the attribute types")
    worst = anim_mismatch(compose(t, q, s), L, t, s, type_names)
    if worst.within_precision:
        return None
    if not worst.plausible:
        qn = np.abs(np.linalg.norm(q, axis=1) - 1.0)
        why = "rotations are not unit quaternions" if qn.max(initial=0.0) > 1e-4 else \
            "check the attribute types"
        raise AnimationError(f"{apath}: the animation values at time {time:g} do not compose to "
                             f"UsdSkel's joint transforms (off by {worst.rel:.2g} of their size; "
                             f"{why}); fix the animation data")
    return worst


def _decompose_rest(M: np.ndarray):
    """Translation, (w,x,y,z) rotation and scale of row-vector local matrices."""
    from usdlattice.solve.pose import decompose

    return decompose(M)


def _parents(skel_prim):
    from pxr import UsdSkel

    skel = UsdSkel.Skeleton(skel_prim)
    topo = UsdSkel.Topology(skel.GetJointsAttr().Get())
    return np.array([topo.GetParent(i) for i in range(topo.GetNumJoints())], dtype=np.int64)


def _skel_query(skel_prim):
    """A populated ``UsdSkel.Cache`` and the Skeleton's ``SkeletonQuery``."""
    from pxr import UsdSkel

    cache = UsdSkel.Cache()
    root = UsdSkel.Root.Find(skel_prim)
    if root:
        cache.Populate(root, _predicate())
    query = cache.GetSkelQuery(UsdSkel.Skeleton(skel_prim))
    if not query:
        raise SkeletonError(f"{skel_prim.GetPath()}: invalid Skeleton (check joints, "
                            "restTransforms and bindTransforms have one entry per joint)")
    return cache, query


def _sample_world(stage, info, skel_prim, times):
    from pxr import Usd, UsdGeom

    _, q = _skel_query(skel_prim)
    out = []
    for t in times:
        tc = Usd.TimeCode(float(t))
        # skeleton space times the prim's local-to-world (right inside instances too)
        W = _matrices(q.ComputeJointSkelTransforms(tc)) @ \
            np.array(UsdGeom.XformCache(tc).GetLocalToWorldTransform(skel_prim), dtype=np.float64)
        out.append(_to_meters(W, info.meters_per_unit))
    return np.stack(out)
