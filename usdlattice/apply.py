"""The ``apply`` job: read → obstacles → avoid → write → report (→ render).

``run(options)`` returns the report dict. It never writes the source; outputs are
committed atomically at the end (see :mod:`usdlattice.usd.write`).
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from typing import TYPE_CHECKING

from . import __version__
from . import constants as K
from .errors import AlreadyDeformedError, OutputError, SettingsError

if TYPE_CHECKING:  # the methods (and SciPy under them) load when a job runs, not on import
    from usdlattice.methods import Settings


def deform(motion, obstacles, settings, anim_to_skel=None, progress=None):
    """:func:`usdlattice.methods.deform`, imported when first called: ``usdlattice --help``,
    ``evaluate`` and usage errors do not load the methods and SciPy."""
    from usdlattice.methods import deform as _deform

    return _deform(motion, obstacles, settings, anim_to_skel, progress)


def evaluate(*args, **kwargs):
    """:func:`usdlattice.qa.metrics.evaluate`, imported when first called."""
    from usdlattice.qa.metrics import evaluate as _evaluate

    return _evaluate(*args, **kwargs)


@dataclass
class Options:
    """Command-line options of ``apply`` (None = not given)."""

    stage: str
    out: str | None = None
    skeletons: list | None = None
    obstacles: list | None = None
    obstacle_skeletons: list | None = None
    cell_size: float | None = None
    body_radius: float | None = None
    body: str | None = None  # "skin" | "capsules"; None: the skin when meshes are bound
    margin: float | None = None
    method: str | None = None
    max_iterations: int | None = None
    rom_margin: float | None = None
    solver: str = "ours"
    max_vertices: int = K.MAX_VERTICES
    jobs: int = 0
    ground: str | None = None
    report: str | None = None
    force: bool = False
    render: bool = False
    movie: str | None = None
    extra: dict = field(default_factory=dict)


#: The options that decide the written layers. With the source layers' content
#: (:func:`layer_hashes`) and the version they are what ``usdlattice batch`` compares
#: to skip a shot whose outputs are up to date (``--jobs`` is left out: the layers are
#: byte-identical for any value).
REQUEST_FIELDS = ("skeletons", "obstacles", "obstacle_skeletons", "cell_size", "body_radius",
                  "body", "margin", "method", "max_iterations", "rom_margin", "solver",
                  "max_vertices", "ground")


def request_record(opts: "Options") -> dict:
    """The options of :data:`REQUEST_FIELDS` as given (None = not given), JSON-ready."""
    return json.loads(json.dumps({k: getattr(opts, k) for k in REQUEST_FIELDS}))


def file_hash(path: str) -> str | None:
    """The first 16 hex digits of the sha256 of a file's bytes (None if it cannot be read)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return h.hexdigest()[:16]


def layer_hashes(paths, out_dir: str) -> dict:
    """:func:`file_hash` of every layer file the stage used (sublayers, references,
    payloads; a .usdz package as one file), keyed by its path relative to ``out_dir``."""
    # a layer inside a package ("pkg.usdz[inner.usda]") is hashed as the package
    files = [p.split("[", 1)[0] if p.endswith("]") and not os.path.exists(p) else p
             for p in paths]
    return {rel: file_hash(p) for rel, p in zip(_rel_ids(files, out_dir), files)}


def _digest(sd, obstacles) -> str:
    h = hashlib.sha256()
    for arr in (sd.motion.times, sd.anim.translations, sd.anim.rotations, sd.anim.scales,
                obstacles.centers, obstacles.radii, obstacles.capsules):
        a = np.ascontiguousarray(np.asarray(arr, dtype=np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update("\n".join(obstacles.names).encode())
    return h.hexdigest()[:16]


def _own_layers(stage):
    """The layers of ``stage`` that usdlattice wrote: in its layer stack, or brought in by a
    reference, a payload or a value clip (a shot that references an earlier result)."""
    from usdlattice.usd.write import MARKER

    mine = []
    for layer in sorted(stage.GetUsedLayers(), key=lambda lay: lay.identifier):
        data = layer.customLayerData or {}
        if MARKER in data:
            mine.append(layer.identifier)
    return mine


def _settings_for(sd, opts: Options, warn) -> tuple:
    try:
        from usdlattice.usd.settings import authored_deformer_settings, resolve
    except ImportError:  # pragma: no cover - schema module missing
        authored = {}

        def resolve(cli, authored):
            out = {k: v for k, v in cli.items() if v is not None}
            return out
    else:
        authored = authored_deformer_settings(sd.settings_prim)
    cli = dict(cell_size=opts.cell_size, body_radius=opts.body_radius, margin=opts.margin,
               method=opts.method, max_iterations=opts.max_iterations, ground=opts.ground,
               rom_margin=opts.rom_margin)
    eff = resolve(cli, authored)
    from usdlattice.methods import Settings

    s = Settings(solver=opts.solver, max_vertices=opts.max_vertices, jobs=opts.jobs)
    for k in ("cell_size", "body_radius", "margin", "method", "max_iterations", "rom_margin"):
        if eff.get(k) is not None:
            setattr(s, k, type(getattr(s, k))(eff[k]))
    sources = eff.get("sources", {})
    from usdlattice.solve.size import default_scale

    s.default_scale = default_scale(sd.motion.positions, sd.motion.parents, sd.motion.world)
    if s.default_scale != 1.0:
        # a toy or a giant: the defaults neither given nor authored follow its size
        if sources.get("cell_size", "default") == "default":
            s.cell_size = K.CELL_SIZE * s.default_scale
        if sources.get("body_radius", "default") == "default":
            s.body_radius = K.BODY_RADIUS * s.default_scale
    if sources.get("margin", "default") == "default":
        # neither given nor authored: the default margin follows the body radius (an eighth)
        s.margin = s.body_radius * (K.MARGIN / K.BODY_RADIUS)
    for name, v in (("cell size", s.cell_size), ("body radius", s.body_radius)):
        if not (np.isfinite(v) and v > 0):
            raise SettingsError(f"{name} {v!r} must be a positive number of meters")
    if not (np.isfinite(s.margin) and s.margin >= 0):
        raise SettingsError(f"margin {s.margin!r} must be zero or a positive number of meters")
    enabled = eff.get("enabled", True)
    return s, eff, bool(enabled if enabled is not None else True)


@dataclass
class _Job:
    """The opened stage and where its outputs go (the first step's result)."""

    stage: object
    info: object
    path: str
    out_dir: str
    paths: object
    sources: list
    selected: list
    diags: list


@dataclass
class _Done:
    """One skeleton read, deformed and measured."""

    sd: object
    settings: Settings
    obstacles: object
    result: object
    report: dict
    settings_out: dict
    digest: str


class _Say:
    """The caller's warning and summary callbacks (each obstacle warning said once)."""

    def __init__(self, warn, info):
        self._warn = warn or (lambda m: None)
        self.info = info or (lambda m: None)
        self._said = set()
        self.warnings = []      # every warning said, in order (the report's ``warnings``)

    def warn(self, msg):
        self.warnings.append(msg)
        self._warn(msg)

    def once(self, msg):
        if msg not in self._said:
            self._said.add(msg)
            self.warn(msg)


#: NumPy submodules that SciPy's array-API shim (``scipy._lib.array_api_compat``) touches,
#: with ``hasattr`` on every name NumPy has, and never uses: 0.15-0.2 s of every start.
LAZY_NUMPY = ("numpy.f2py", "numpy.testing")


def _lazy_numpy_extras() -> None:
    """Make :data:`LAZY_NUMPY` lazy modules (:class:`importlib.util.LazyLoader`) unless
    they are imported already: each is executed on its first attribute access, so any
    real use of it works as before, and touching it costs nothing."""
    import importlib.util
    import sys

    import numpy

    for name in LAZY_NUMPY:
        if name in sys.modules:
            continue
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            continue
        spec.loader = importlib.util.LazyLoader(spec.loader)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        # numpy's own __getattr__ imports the submodule; with it set, it is not called
        setattr(numpy, name.rpartition(".")[2], mod)


def preload() -> None:
    """Import the libraries a job needs (the methods and metrics with SciPy under them,
    ``pxr.Usd`` and the schemas it reads) before :func:`run` starts its clock: the
    report's timings count the job, and the imports count as process start, as NumPy's
    always did. Importing this module stays light (``--help``, ``evaluate``)."""
    _lazy_numpy_extras()
    import usdlattice.methods  # noqa: F401
    import usdlattice.qa.metrics  # noqa: F401
    from usdlattice.usd import read

    read.preload()


def run(opts: Options, progress=None, warn=None, info_cb=None) -> dict:
    """Run the whole ``apply`` job: open and check, then for each skeleton read, settings,
    obstacles, deform and measure; write; report; render.

    Parameters
    ----------
    opts : Options
    progress : callable(stage: str, done: int, total: int), optional
    warn : callable(str), optional
        One-line warnings.
    info_cb : callable(str), optional
        One-line summaries (per skeleton).

    Returns
    -------
    dict
        The report (also written to ``opts.report``).
    """
    preload()
    say = _Say(warn, info_cb)
    t_start = time.perf_counter()
    timings = {}
    t0 = time.perf_counter()
    job = _open_and_check(opts, say)
    timings["open"] = time.perf_counter() - t0
    done = [_deform_skeleton(job, skel_prim, anim_prim, opts, progress, say)
            for skel_prim, anim_prim in job.selected]
    t0 = time.perf_counter()
    _write(job, done, opts, progress)
    timings["write"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if _between_keys(job, done, opts, say):
        timings["between_keys"] = time.perf_counter() - t0
    report = {"usdlattice": __version__, "source": opts.stage,
              "outputs": {"lattice": job.paths.lattice, "anim": job.paths.anim,
                          "root": job.paths.root},
              "skeletons": [d.report for d in done], "warnings": say.warnings, "timings_s": {}}
    if opts.render or opts.movie:
        t0 = time.perf_counter()
        report["renders"] = _render(opts, job.info, done, job.paths, job.out_dir)
        timings["render"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    report["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
    report["usd_diagnostics"] = len(job.diags)
    if opts.report:
        _write_report(opts.report, report)
    return report


def _open_and_check(opts: Options, say: _Say) -> _Job:
    """Open the stage and refuse, before anything is computed or created, what cannot be
    written: a stage that already holds our output, outputs over a source or inside a
    package, an unwritable folder, existing outputs without ``--force``, a bad report path."""
    from usdlattice.usd import read, write

    diags = []
    stage_path = os.path.abspath(opts.stage)
    stage = read.open_stage(stage_path, diags)
    if diags:
        say.warn(f"USD reported {len(diags)} diagnostic line(s) opening {opts.stage}, the first: "
                 f"{read._squash(diags[0])}")
    mine = _own_layers(stage)
    if mine and not opts.force:
        raise AlreadyDeformedError(
            f"{opts.stage}: already contains usdlattice output ({', '.join(os.path.basename(m) for m in mine)}); "
            "apply to the original stage, or pass --force to deform again")
    info = read.stage_info(stage, stage_path)
    out_dir = os.path.abspath(opts.out) if opts.out else os.path.dirname(stage_path)
    paths = write.output_paths(stage_path, out_dir)
    sources = read.source_files(stage)   # value clips' layers too
    for p in paths.all():
        rp = os.path.realpath(p)
        if any(rp == os.path.realpath(s) for s in sources):
            raise OutputError(f"{p}: would overwrite a source layer; choose another --out")
        pkg = _enclosing_package(os.path.dirname(os.path.realpath(p)))
        if pkg:
            raise OutputError(f"--out {out_dir}: cannot write inside the .usdz package {pkg}; "
                              "choose a folder for --out")
    write.precheck_out_dir(out_dir)
    write.check_overwrite(paths.all(), opts.force)
    if opts.report:
        _check_report_path(opts.report, sources, paths.all())
    if opts.movie:
        _check_movie_path(opts.movie, sources, paths.all())
    selected = read.select_skeletons(stage, stage_path, opts.skeletons,
                                     exclude=opts.obstacle_skeletons or ())
    return _Job(stage=stage, info=info, path=stage_path, out_dir=out_dir, paths=paths,
                sources=sources, selected=selected, diags=diags)


def _read_obstacles(job: _Job, sd, settings: Settings, eff: dict, opts: Options, say: _Say):
    """Spheres near the body (the broad phase: solve/broadphase.py), other characters'
    capsules (``--obstacle-skeleton``) and the ground mesh.

    Returns the near obstacles, and a function giving the obstacles near either the
    source or a result pose (for measuring the result against every sphere it reaches).
    """
    from usdlattice.solve import broadphase
    from usdlattice.usd import scene

    times = sd.motion.times
    P = sd.motion.positions
    sset = scene.read_sphere_set(job.stage, job.info, times, opts.obstacles, say.once,
                                 own=[str(p.GetPath()) for p, _ in job.selected])
    hidden = [sset.names[i] for i in np.flatnonzero(sset.never_there())]
    if hidden:
        # a hidden proxy is no obstacle (visibility is the obstacle's on/off): say so once
        say.once(f"{len(hidden)} sphere(s) invisible (or of radius 0) at every time are not "
                 f"obstacles, the first {hidden[0]}; make them visible to avoid them")
    reach = broadphase.reach_for(P, sd.motion.up, settings.body_radius, settings.margin)
    # a sphere with the whole body inside it on every frame is a dome or a set's
    # enclosure: no edit a TD keeps takes a character out of it
    obst, ids, enclosed = broadphase.near_obstacles(sset, [P], reach, settings.body_radius,
                                                      sd.motion.up)
    if enclosed.size:
        say.warn(f"{sd.motion.skeleton}: {broadphase.enclosure_note(sset, enclosed)}")
    if opts.obstacle_skeletons:
        caps, names = scene.read_capsule_obstacles(job.stage, job.info, times,
                                                  opts.obstacle_skeletons,
                                                  settings.body_radius, say.warn)
        obst.capsules, obst.capsule_names = caps, names
        obst.capsule_radii = np.full(caps.shape[1], settings.body_radius)
    if eff.get("ground"):
        settings.ground_heights = scene.read_ground(job.stage, job.info, eff["ground"], times)

    def near_result(Q):
        more = np.setdiff1d(np.union1d(ids, sset.near(Q, reach)), enclosed)
        if more.size == ids.size:
            return None
        out = sset.take(more)
        out.capsules, out.capsule_names = obst.capsules, obst.capsule_names
        out.capsule_radii = obst.capsule_radii
        return out

    return obst, near_result


def _deform_skeleton(job: _Job, skel_prim, anim_prim, opts: Options, progress, say: _Say) -> _Done:
    """Read one skeleton, resolve its settings, read its obstacles, deform and measure."""
    from usdlattice.usd import read

    ts = {}
    t0 = time.perf_counter()
    cb = None if progress is None else (lambda d, n=None: progress("read", d, None))
    sd = read.read_skeleton(job.stage, job.info, skel_prim, anim_prim, cb, warn=say.warn)
    ts["read"] = time.perf_counter() - t0
    from usdlattice.solve.body import require_body

    require_body(sd.motion)
    settings, eff, enabled = _settings_for(sd, opts, say.warn)
    _check_body_sizes(sd.motion, settings, say.warn, _named_by(eff, sd.settings_prim))
    t0 = time.perf_counter()
    skin = _read_body(sd, opts, settings, say)
    ts["read_skin"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    obst, near_result = _read_obstacles(job, sd, settings, eff, opts, say)
    obst_all = obst
    ts["obstacles"] = time.perf_counter() - t0
    if not enabled:
        say.warn(f"{sd.motion.skeleton}: usdlattice:enabled is false; motion left unchanged")
        settings.method = "paper"
        obst = type(obst)(names=[], centers=np.zeros((sd.motion.n_frames, 0, 3)),
                          radii=np.zeros((sd.motion.n_frames, 0)))
    res = deform(sd.motion, obst, settings, sd.anim.anim_to_skel, progress)
    undriven = _undriven_moved(sd, res)
    if undriven:
        say.warn(f"{sd.motion.skeleton}: joint(s) "
                 f"{', '.join(sd.motion.joints[j].split('/')[-1] for j in undriven[:5])} are not "
                 f"in the animation {sd.anim.path}, so they keep their rest transforms "
                 "(an override cannot move them)")
    # the result may come near spheres the source's broad phase left out
    reached = near_result(res.world[:, :, 3, :3])
    if reached is not None:
        obst_all = reached
    if not enabled or reached is not None:
        # measure, report and render the pose that is written, against the real obstacles
        from usdlattice.solve.body import frame_penetration

        obst = obst_all
        if res.body is not None:   # the skin is the body: its depth
            res.pen_before = res.body.frame_penetration(sd.motion.world, obst)
            res.pen_after = res.body.frame_penetration(res.world, obst)
        else:
            res.pen_before = frame_penetration(sd.motion.positions, res.bones, obst,
                                               settings.body_radius)
            res.pen_after = frame_penetration(res.world[:, :, 3, :3], res.bones, obst,
                                              settings.body_radius)
    for p, c, lo, hi in res.nonrigid:
        if p >= 0 and c >= 0:
            say.warn(f"{sd.motion.skeleton}: bone {sd.motion.joints[p].split('/')[-1]} -> "
                     f"{sd.motion.joints[c].split('/')[-1]} changes length "
                     f"({lo:.3f}-{hi:.3f} m); left out of the body")
    if skin is not None:
        from usdlattice.usd.skin import unmodeled_notes

        res.notes = list(res.notes) + unmodeled_notes(skin, settings.margin)
    for note in res.notes:
        say.warn(f"{sd.motion.skeleton}: {note}")
    ts.update(res.timings)
    t0 = time.perf_counter()
    metrics = evaluate(sd.motion.positions, res.world[:, :, 3, :3], res.bones, obst,
                       settings.body_radius, sd.motion.up, res.ground, sd.motion.times,
                       job.info.tcps, res.in_body)
    metrics["plausibility"] = _plausibility(sd.motion, res.world, res, settings, job.info.tcps)
    shear = _shear_note(sd.motion, res.world, res.bones, metrics["bone_length_change"])
    if shear:
        res.notes = list(res.notes) + [shear]
        say.warn(f"{sd.motion.skeleton}: {shear}")
    ts["metrics"] = time.perf_counter() - t0
    body_rep = {"kind": "capsules", "radius_m": settings.body_radius}
    if skin is not None:
        from usdlattice.solve.skin import fit_skin, skin_penetration

        t0 = time.perf_counter()
        fitted = res.body if res.body is not None else fit_skin(skin, sd.motion.world, res.bones)
        from usdlattice.qa.metrics import frame_eps

        metrics["skin_penetration_m"] = skin_penetration(   # the method measured the source
            fitted, sd.motion.world, res.world, obst,
            before=res.pen_before if res.body is not None else None,
            eps=frame_eps(sd.motion.positions, res.in_body, sd.motion.up, res.ground))
        ts["skin_metrics"] = time.perf_counter() - t0
        if res.body is not None:
            body_rep = res.body.report(sd.motion.joints)
    eff_out = {"cell_size_m": settings.cell_size, "body_radius_m": settings.body_radius,
               "margin_m": settings.margin, "method": settings.method,
               "max_iterations": settings.max_iterations, "rom_margin_deg": settings.rom_margin,
               "solver": settings.solver}
    if settings.default_scale != 1.0:   # a toy or a giant: the defaults followed its size
        eff_out["default_scale"] = settings.default_scale
    rep = _skeleton_report(sd, settings, enabled, res, metrics, eff_out, ts)
    rep["body"] = body_rep
    # the body's own measure, next to the capsules': what the method cleared and the
    # summary line gives (the skin where meshes are bound and the skin is the body)
    rep["body_penetration_m"] = metrics["skin_penetration_m"] if body_rep["kind"] == "skin" \
        else metrics["penetration_m"]
    _summarize(sd, metrics if body_rep["kind"] != "skin" else
               dict(metrics, penetration_m=metrics["skin_penetration_m"]), say)
    return _Done(sd=sd, settings=settings, obstacles=obst, result=res, report=rep,
                 settings_out=eff_out, digest=_digest(sd, obst))


def _between_keys(job: _Job, done: list, opts: Options, say: _Say) -> bool:
    """Where a skeleton's keys are denser than whole time codes and off them (deformed as
    they are: :func:`usdlattice.usd.read.frame_times`), measure the written result at the
    whole time codes a renderer draws between them, as UsdSkel poses it there
    (:func:`usdlattice.qa.evaluate.between_keys_penetration`): the report's
    ``metrics.between_keys_penetration_m``, and a note and a warning where it is deeper
    there than at the keys. Returns whether any skeleton was measured."""
    from usdlattice.usd import read

    todo = [d for d in done if read.drawn_between(d.sd.motion.times, job.info.frame_step).size]
    if not todo:
        return False
    from usdlattice.qa.evaluate import between_keys_note, between_keys_penetration
    from usdlattice.qa.metrics import frame_eps

    r_stage = read.open_stage(job.paths.root)
    r_info = read.stage_info(r_stage, job.paths.root)
    for d in todo:
        m, res = d.sd.motion, d.result
        between = between_keys_penetration(
            job.stage, job.info, job.stage.GetPrimAtPath(m.skeleton), r_stage, r_info,
            r_stage.GetPrimAtPath(m.skeleton), m, opts.obstacles, res.bones,
            d.settings.body_radius, frame_eps(m.positions, res.in_body, m.up, res.ground),
            body=res.body)
        if between is None:
            continue
        d.report["metrics"]["between_keys_penetration_m"] = between
        skin = d.report.get("body", {}).get("kind") == "skin"
        note = between_keys_note(between, d.report["body_penetration_m"]["after"]["max"], skin)
        if note:
            d.report["notes"].append(note)
            say.warn(f"{m.skeleton}: {note}")
    return True


def _shear_note(motion, world, bones, change) -> str:
    """Why bone lengths changed, where they did beyond ``BONE_CHANGE_NOTE``: a joint
    above the worst bone with a non-uniform scale shears the frames below it, so a
    bone there changes length as it turns (in the source too), and the refit, which
    turns bones, does not keep those lengths. Empty where the lengths are kept."""
    from usdlattice import constants as K
    from usdlattice.solve.pose import local_from_world

    if not len(bones) or change["max_relative"] <= K.BONE_CHANGE_NOTE:
        return ""
    P0, P1 = motion.world[:, :, 3, :3], world[:, :, 3, :3]
    Ls = np.linalg.norm(P0[:, bones[:, 1]] - P0[:, bones[:, 0]], axis=-1)
    Lr = np.linalg.norm(P1[:, bones[:, 1]] - P1[:, bones[:, 0]], axis=-1)
    rel = np.abs(Lr - Ls) / np.maximum(Ls, 1e-9)
    f, b = np.unravel_index(int(np.argmax(rel)), rel.shape)
    name = [j.split("/")[-1] for j in motion.joints]
    a, c = int(bones[b, 0]), int(bones[b, 1])
    L = local_from_world(motion.world, motion.skel_world, motion.parents)
    n = np.linalg.norm(L[:, :, :3, :3], axis=-1)                 # (F,J,3) axis scales
    uneven = (n.max(axis=-1) / np.maximum(n.min(axis=-1), 1e-300) - 1.0).max(axis=0)
    above, j = [], int(motion.parents[a])     # the bone's own joint's scale keeps its length
    while j >= 0:
        if uneven[j] > K.BONE_CHANGE_NOTE:
            above.append(name[j])
        j = int(motion.parents[j])
    why = (f"{', '.join(above[::-1])} above it {'has' if len(above) == 1 else 'have'} a "
           "non-uniform scale, under which a bone's length depends on its direction, and the "
           "pose refit turns bones without keeping those lengths") if above else \
        "no joint above it has a non-uniform scale"
    return (f"bone lengths change by up to {change['max_relative'] * 100:.2g} % "
            f"({name[a]} -> {name[c]} at time {float(motion.times[f]):g}, "
            f"{float(np.abs(Lr - Ls)[f, b]) * 100:.2g} cm): {why}")


def _plausibility(motion, world, res, settings, tcps) -> dict:
    """Hinges, twist, range of motion, pops and the hips' drop of the written pose
    (:func:`usdlattice.qa.plausibility.plausibility`)."""
    from usdlattice.qa.plausibility import plausibility

    return plausibility(motion.world, world, motion.skel_world, motion.parents, res.chained,
                        res.in_body, motion.times / float(tcps), motion.up, res.ground,
                        motion.joints, settings.rom_margin)


def _read_body(sd, opts: Options, settings, say: _Say):
    """The skin bound to the skeleton (None without one), always measured; the default
    method takes it as the body (``settings.skin``) unless ``--body capsules``."""
    from usdlattice.usd.skin import read_skin

    skin = read_skin(sd.settings_prim, sd.motion.joints, sd.meters_per_unit, say.once)
    if skin is None and opts.body == "skin":
        raise SettingsError(f"{sd.motion.skeleton}: --body skin, but no mesh with joint "
                            "influences is bound to this Skeleton; use --body capsules")
    if opts.body == "capsules":
        return skin
    if skin is not None and settings.method == "default":
        settings.skin = skin
    elif skin is not None and opts.body == "skin":
        say.once(f"{sd.motion.skeleton}: --method {settings.method} deforms with capsules of "
                 "--body-radius; the skin is only measured")
    return skin


def _skeleton_report(sd, settings, enabled, res, metrics, eff_out, ts) -> dict:
    """One skeleton's entry of the ``--report`` JSON."""
    lat = res.solves[0].lattice if res.solves else None
    n_targets = int(sum(len(s.targets.index) for s in res.solves))
    n_fixed = int(sum(len(s.pinned) for s in res.solves)) + n_targets
    return {
        "skeleton": sd.motion.skeleton, "animation": sd.anim.path,
        "frames": sd.motion.n_frames, "joints": sd.motion.n_joints,
        "method": settings.method if enabled else "disabled",
        "lattice": {"shape": list(lat.shape) if lat else [0, 0, 0],
                    "vertices": int(sum(s.lattice.n_vertices for s in res.solves)),
                    "cell_size_m": settings.cell_size, "targets": n_targets,
                    "fixed": n_fixed, "windows": len(res.solves)},
        "penetration_m": metrics["penetration_m"],
        "metrics": {k: v for k, v in metrics.items() if k != "penetration_m"},
        "iterations": res.iterations,
        "window_iterations": list(res.window_iterations),
        "clearance_deficit_m_by_iteration": [round(r, 6) for r in res.residuals],
        "arap": {"factorisations": res.factorisations, "solves": res.arap_solves,
                 "low_rank_updates": res.low_rank_updates, "jobs": res.jobs},
        "settings": eff_out,
        "guard": dict(res.guard),
        "hips_held": dict(res.hold),
        "edits": {"kept": res.edits.get("kept", "as_it_stands"),
                  "faults": dict(res.edits.get("faults", {}))},
        "notes": list(res.notes),
        "timings_s": {k: round(v, 4) for k, v in ts.items()},
    }


def _summarize(sd, metrics, say: _Say):
    """The one summary line per skeleton."""
    b, a = metrics["penetration_m"]["before"], metrics["penetration_m"]["after"]
    if b["max"] <= 0:
        say.info(f"{sd.motion.skeleton}: no obstacle touches the body; motion left unchanged")
    else:
        say.info(f"{sd.motion.skeleton}: {sd.motion.n_frames} frames, penetration max "
                 f"{b['max'] * 100:.1f} -> {a['max'] * 100:.1f} cm, sum {b['sum']:.3f} -> "
                 f"{a['sum']:.3f} m over {b['frames']} -> {a['frames']} frames")


def _write(job: _Job, done: list, opts: Options, progress):
    """Build the three layers (provenance in each) and commit them together."""
    from usdlattice.usd import write

    effective = {d.sd.motion.skeleton: d.settings_out for d in done}
    digests = {d.sd.motion.skeleton: d.digest for d in done}
    skeletons = [d.sd for d in done]
    results = [d.result for d in done]
    # the files read since opening (a value clip USD opened only for its values, say)
    job.sources = job.sources + [lyr.realPath for lyr in job.stage.GetUsedLayers()
                                 if lyr.realPath and lyr.realPath not in job.sources]
    custom = {"usdlattice": {"version": __version__,
                             "settings": json.dumps(effective, sort_keys=True),
                             "sources": json.dumps(sorted(_rel_ids(job.info.layer_ids, job.out_dir))),
                             "digest": json.dumps(digests, sort_keys=True),
                             "layers": json.dumps(layer_hashes(job.sources, job.out_dir),
                                                  sort_keys=True),
                             "request": json.dumps(request_record(opts), sort_keys=True)}}
    anim_layer = write.build_anim_layer(job.info, skeletons, results, dict(custom, role="anim"))
    lat_layer = write.build_lattice_layer(job.info, skeletons, results, dict(custom, role="lattice"))
    root_layer = write.build_root_layer(job.info, job.paths, dict(custom, role="root"))
    write.check_out_dir(job.out_dir, job.sources)
    if progress is not None:
        progress("write", 0, 3)
    write.commit_layers({job.paths.lattice: lat_layer, job.paths.anim: anim_layer,
                         job.paths.root: root_layer}, job.sources)
    opts.extra["committed"] = True  # an interruption from here on leaves the new layers


def _named_by(eff, prim) -> dict:
    """How a message names each length setting: its option where it was given on the
    command line (or is the default), else the attribute authored on the Skeleton
    ``prim`` or its SkelRoot (``/Char/Skel.usdlattice:margin``)."""
    from usdlattice.usd.settings import setting_attribute

    sources = (eff or {}).get("sources", {})
    out = {}
    for key in ("cell_size", "body_radius", "margin"):
        attr = setting_attribute(prim, key) if (sources.get(key) == "authored" and
                                                prim is not None) else None
        out[key] = attr or "--" + key.replace("_", "-")
    return out


def _check_body_sizes(motion, settings, warn, named=None):
    """The lengths against the body's size: refuse a ``--body-radius`` or ``--margin``
    over ``SIZE_MAX_BODIES`` body lengths and a cell giving under ``CELLS_MIN_REFUSE``
    cells along it; warn when the body spans fewer than 3 lattice cells along its longest
    axis, i.e. the character is tiny for the cell size (and suggest a cell size from the
    body height). ``named``: how the messages name each setting (:func:`_named_by`;
    default, its option)."""
    from usdlattice.solve.body import body_extent

    named = named or _named_by(None, None)
    P = motion.positions
    if P.size == 0:
        return
    ext = body_extent(P, motion.parents, motion.world)  # largest per-frame extent, per axis
    if not np.all(np.isfinite(ext)):
        return
    a = int(np.argmax(ext))  # the body's height for a standing character
    length = float(ext[a])
    what = "height" if a == motion.up else f"length along {'xyz'[a]}"
    for key, v in (("body_radius", settings.body_radius), ("margin", settings.margin)):
        flag = named[key]
        if length > 0 and v > K.SIZE_MAX_BODIES * length:
            # a capsule or a clearance many times the character: nothing it can clear
            drop = "leave it out" if flag.startswith("--") else "remove it"
            raise SettingsError(f"{flag} {v:g} m is {v / length:.3g} times the body {what} "
                                f"({length:.3g} m); give it in meters for this character, or "
                                f"{drop} for its default")
    h = settings.cell_size
    cells = (ext[a] + 2.0 * settings.body_radius) / h
    if cells >= 3:
        return
    if cells < K.CELLS_MIN_REFUSE:
        # a cell a million times the body: the lattice's arithmetic loses the body entirely
        raise SettingsError(f"{named['cell_size']} {h:g} m is "
                            f"{h / max(length, 1e-300):.3g} times the body {what} "
                            f"({length:.3g} m): nothing of the body bends in a lattice that "
                            f"coarse; use --cell-size {_round_down(length / 15.0):g} (about "
                            f"1/15 of it) or leave it out")
    msg = (f"{motion.skeleton}: the body spans only {cells:.1f} lattice cells along "
           f"{'xyz'[a]} (body {what} {length:.3g} m, --cell-size {h:g} m), too coarse to bend "
           "around obstacles")
    suggest = _round_down(length / 15.0)
    if suggest > 0:
        msg += f"; use --cell-size {suggest:g} or smaller (about 1/15 of the body {what})"
        radius = _round_down(length / 20.0)
        if settings.body_radius > 0.25 * length and radius > 0:  # the default radius is huge too
            msg += f" with --body-radius {radius:g}"
    warn(msg)


def _round_down(x: float) -> float:
    """``x`` rounded down to two significant digits (0 for non-positive ``x``)."""
    if not (np.isfinite(x) and x > 0):
        return 0.0
    e = 10.0 ** (np.floor(np.log10(x)) - 1)
    return float(np.floor(x / e * (1 + 1e-12)) * e)


def _check_file_target(flag, path, sources, outputs, example, create=False):
    """A file ``path`` given by ``flag``: not a source layer, not one of the layers this run
    writes, not a folder, in a writable folder (one that exists, or, with ``create``,
    whose nearest existing ancestor is a folder)."""
    rp = os.path.realpath(path)
    if any(rp == os.path.realpath(s) for s in sources):
        raise OutputError(f"{flag} {path}: would overwrite a source layer; choose another path")
    if any(rp == os.path.realpath(o) for o in outputs):
        raise OutputError(f"{flag} {path}: is one of the layers this run writes; choose "
                          "another path")
    if os.path.isdir(path):
        raise OutputError(f"{flag} {path}: is a folder; give a file name such as {example}")
    parent = os.path.dirname(os.path.abspath(path))
    if create:
        from usdlattice.usd.write import nearest_existing

        parent = nearest_existing(parent)
        if not os.path.isdir(parent):
            raise OutputError(f"{flag} {path}: cannot create its folder ({parent} is a file, "
                              "not a folder); choose another path")
    elif not os.path.isdir(parent):
        raise OutputError(f"{flag} {path}: the folder {parent} does not exist; create it or "
                          "choose another path")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {path}: the folder {parent} is not writable; choose another "
                          "path")


def _check_movie_path(path, sources, outputs=()):
    """``--movie`` (written after the layers, so checked before them; ``render.movie``
    refuses a bad name too, but only then): ``.gif`` or ``.mp4``, a file in an existing,
    writable folder, not over a layer."""
    if os.path.splitext(path)[1].lower() not in (".gif", ".mp4"):
        raise OutputError(f"cannot write a movie as {os.path.basename(path)}: use .gif or .mp4")
    _check_file_target("--movie", path, sources, outputs, "qa.gif")


def _check_report_path(path, sources, outputs=()):
    """``--report`` must be a writable file path that is not a source layer or one of the
    layers this run writes (its folders are made)."""
    _check_file_target("--report", path, sources, outputs, "report.json", create=True)
    if os.path.isfile(path):
        try:    # opened for appending, not written: an immutable or read-only file fails
            with open(path, "a"):
                pass
        except OSError as exc:
            raise OutputError(f"--report {path}: cannot write it ({exc.strerror}); choose "
                              "another path") from None


def _enclosing_package(folder):
    """The .usdz file (an existing file, not a folder) at or above ``folder``, or None."""
    p = os.path.abspath(folder)
    while True:
        if os.path.isfile(p) and p.lower().endswith(".usdz"):
            return p
        up = os.path.dirname(p)
        if up == p:
            return None
        p = up


def _undriven_moved(sd, res) -> list:
    """Joints the SkelAnimation does not drive that the deformation asked to move.

    Such joints take the Skeleton's rest transforms (UsdSkel.AnimMapper), so the pose
    refit and the leg IK keep their source local transforms (:class:`RefitPlan`,
    :func:`usdlattice.solve.ik.leg_chains`); this only finds the ones whose moved position
    (``res.Q``) the written pose could not follow, for the warning. A leaf (a DCC's end
    joint) is left out: it hangs from its parent as the parent turns, and has nothing below
    it to bend.

    Returns
    -------
    list of int
    """
    a2s = sd.anim.anim_to_skel
    driven = np.zeros(sd.motion.n_joints, bool)
    driven[a2s[a2s >= 0]] = True
    par = np.asarray(sd.motion.parents)
    driven[np.setdiff1d(np.arange(len(par)), par[par >= 0])] = True   # leaves
    if driven.all():
        return []
    from usdlattice.solve.feet import length_scale

    P = sd.motion.positions
    in_body = res.in_body        # the method's body joints (as joint_classes gives them)
    tol = 1e-6 * length_scale(P[:, in_body] if in_body.any() else P, sd.motion.up, res.ground)
    gap = np.abs(np.asarray(res.Q) - res.world[:, :, 3, :3]).max(axis=(0, 2))
    return [int(j) for j in np.flatnonzero(~driven & (gap > tol))]


def _rel_ids(ids, out_dir):
    out = []
    for i in ids:
        if os.path.isabs(i):
            try:
                out.append(os.path.relpath(i, out_dir).replace(os.sep, "/"))
            except ValueError:
                out.append(i)
        else:
            out.append(i)
    return out


def _write_report(path, report):
    d = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        os.makedirs(d, exist_ok=True)
        text = json.dumps(report, indent=2, sort_keys=True) + "\n"
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp",
                                   dir=d)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise OutputError(f"--report {path}: cannot write ({exc.strerror or exc}); choose "
                          "another path") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def qa_data(sd, res, obstacles_centers, obstacles_radii, settings_body_radius, tcps, title="",
            defects=None, groups=None):
    """Assemble :class:`usdlattice.types.QAData` for the renderers (the skinned mesh is
    drawn where the skin was the body, ``res.body``)."""
    from .types import QAData

    sol = res.solves[0]
    V = sol.lattice.vertices()
    skin = res.body.skin if getattr(res, "body", None) is not None else None
    return QAData(times=sd.motion.times, tcps=tcps, up=sd.motion.up, parents=sd.motion.parents,
                  bones=res.bones, body_radius=settings_body_radius, source=sd.motion.positions,
                  result=res.world[:, :, 3, :3], centers=obstacles_centers, radii=obstacles_radii,
                  pen_before=res.pen_before.max(axis=1) if res.pen_before.size else
                  np.zeros(sd.motion.n_frames),
                  pen_after=res.pen_after.max(axis=1) if res.pen_after.size else
                  np.zeros(sd.motion.n_frames),
                  ground=res.ground, lattice_shape=sol.lattice.shape, lattice_rest=V,
                  lattice_deformed=sol.U, constraint_rest=V[sol.targets.index],
                  constraint_target=sol.targets.position, pinned=V[sol.pinned], title=title,
                  skin=skin, source_world=sd.motion.world if skin is not None else None,
                  result_world=res.world if skin is not None else None, defects=defects,
                  groups=groups)


def _render(opts, info, done, paths, out_dir):
    from usdlattice.qa import plot, render

    from .types import QAData

    stem = os.path.basename(paths.root)[: -len(".deformed.usda")]
    out = {}
    for k, d in enumerate(done):
        sd, res, obst, st = d.sd, d.result, d.obstacles, d.settings
        suffix = "" if k == 0 else f".{k}"
        qa = qa_data(sd, res, obst.centers, obst.radii, st.body_radius,
                     info.tcps, title=f"{stem}  {sd.motion.skeleton}",
                     defects=d.report["metrics"].get("plausibility", {}).get("frames"),
                     groups=QAData.groups_of(obst.names))
        out[sd.motion.skeleton] = {}
        if opts.render:  # --movie alone writes only the movie
            sheet = os.path.join(out_dir, f"{stem}{suffix}.qa.png")
            pen = os.path.join(out_dir, f"{stem}{suffix}.penetration.png")
            render.contact_sheet(qa, sheet)
            plot.penetration_plot(qa, pen)
            out[sd.motion.skeleton].update(sheet=sheet, plot=pen)
        if opts.movie:
            base, ext = os.path.splitext(opts.movie)  # not the first "." of the whole path
            movie = opts.movie if k == 0 else f"{base}{suffix}{ext}"
            render.movie(qa, movie)
            out[sd.motion.skeleton]["movie"] = movie
    return out


__all__ = ["Options", "run", "qa_data", "asdict"]
