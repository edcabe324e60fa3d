"""The ``apply`` job: read → obstacles → avoid → write → report (→ render).

``run(options)`` returns the report dict. It never writes the source; outputs are
committed atomically at the end (see :mod:`usdlattice.write`).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import __version__
from . import constants as K
from .avoid import Settings, deform
from .errors import AlreadyDeformedError, OutputError, SettingsError
from .metrics import evaluate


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
    margin: float | None = None
    method: str | None = None
    max_iterations: int | None = None
    solver: str = "ours"
    max_vertices: int = K.MAX_VERTICES
    ground: str | None = None
    report: str | None = None
    force: bool = False
    render: bool = False
    movie: str | None = None
    extra: dict = field(default_factory=dict)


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
    from .write import MARKER

    mine = []
    for layer in stage.GetLayerStack(includeSessionLayers=False):
        data = layer.customLayerData or {}
        if MARKER in data:
            mine.append(layer.identifier)
    return mine


def _settings_for(sd, opts: Options, warn) -> tuple:
    try:
        from .settings import authored_deformer_settings, resolve
    except ImportError:  # pragma: no cover - schema module missing
        authored = {}

        def resolve(cli, authored):
            out = {k: v for k, v in cli.items() if v is not None}
            return out
    else:
        authored = authored_deformer_settings(sd.settings_prim)
    cli = dict(cell_size=opts.cell_size, body_radius=opts.body_radius, margin=opts.margin,
               method=opts.method, max_iterations=opts.max_iterations, ground=opts.ground)
    eff = resolve(cli, authored)
    s = Settings(solver=opts.solver, max_vertices=opts.max_vertices)
    for k in ("cell_size", "body_radius", "margin", "method", "max_iterations"):
        if eff.get(k) is not None:
            setattr(s, k, type(getattr(s, k))(eff[k]))
    for name, v in (("cell size", s.cell_size), ("body radius", s.body_radius)):
        if not (np.isfinite(v) and v > 0):
            raise SettingsError(f"{name} {v!r} must be a positive number of meters")
    if not (np.isfinite(s.margin) and s.margin >= 0):
        raise SettingsError(f"margin {s.margin!r} must be zero or a positive number of meters")
    enabled = eff.get("enabled", True)
    return s, eff, bool(enabled if enabled is not None else True)


def run(opts: Options, progress=None, warn=None, info_cb=None) -> dict:
    """Run the whole ``apply`` job.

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
    from . import read, write

    warn = warn or (lambda m: None)
    info_cb = info_cb or (lambda m: None)
    t_start = time.perf_counter()
    timings = {}
    diags = []
    t0 = time.perf_counter()
    stage_path = os.path.abspath(opts.stage)
    stage = read.open_stage(stage_path, diags)
    mine = _own_layers(stage)
    if mine and not opts.force:
        raise AlreadyDeformedError(
            f"{opts.stage}: already contains usdlattice output ({', '.join(os.path.basename(m) for m in mine)}); "
            "apply to the original stage, or pass --force to deform again")
    info = read.stage_info(stage, stage_path)
    out_dir = os.path.abspath(opts.out) if opts.out else os.path.dirname(stage_path)
    paths = write.output_paths(stage_path, out_dir)
    sources = [lyr.realPath for lyr in stage.GetUsedLayers() if lyr.realPath]
    for p in paths.all():
        rp = os.path.realpath(p)
        if any(rp == os.path.realpath(s) for s in sources):
            raise OutputError(f"{p}: would overwrite a source layer; choose another --out")
        if ".usdz" in os.path.dirname(os.path.realpath(p)).lower():
            raise OutputError(f"--out {out_dir}: cannot write inside a .usdz package")
    selected = read.select_skeletons(stage, stage_path, opts.skeletons)
    timings["open"] = time.perf_counter() - t0

    skeletons, results, reports, digests, effective = [], [], [], {}, {}
    obstacle_sets = []
    for skel_prim, anim_prim in selected:
        ts = {}
        t0 = time.perf_counter()
        cb = None if progress is None else (lambda d, n=None: progress("read", d, None))
        sd = read.read_skeleton(stage, info, skel_prim, anim_prim, cb)
        ts["read"] = time.perf_counter() - t0
        settings, eff, enabled = _settings_for(sd, opts, warn)
        t0 = time.perf_counter()
        obst = read.read_obstacles(stage, info, sd.motion.times, opts.obstacles, warn)
        if opts.obstacle_skeletons:
            caps, names = read.read_capsule_obstacles(stage, info, sd.motion.times,
                                                      opts.obstacle_skeletons,
                                                      settings.body_radius, warn)
            obst.capsules, obst.capsule_names = caps, names
            obst.capsule_radii = np.full(caps.shape[1], settings.body_radius)
        if settings.ground is None and eff.get("ground"):
            settings.ground, settings.ground_heights = read.read_ground(
                stage, info, eff["ground"], sd.motion.times) if hasattr(read, "read_ground") \
                else (None, None)
        ts["obstacles"] = time.perf_counter() - t0
        if not enabled:
            warn(f"{sd.motion.skeleton}: usdlattice:enabled is false; motion left unchanged")
            settings.method = "paper"
            obst = type(obst)(names=[], centers=np.zeros((sd.motion.n_frames, 0, 3)),
                              radii=np.zeros((sd.motion.n_frames, 0)))
        res = deform(sd.motion, obst, settings, sd.anim.anim_to_skel, progress)
        for p, c, lo, hi in res.nonrigid:
            if p >= 0 and c >= 0:
                warn(f"{sd.motion.skeleton}: bone {sd.motion.joints[p].split('/')[-1]} -> "
                     f"{sd.motion.joints[c].split('/')[-1]} changes length "
                     f"({lo:.3f}-{hi:.3f} m); left out of the body")
        for note in res.notes:
            warn(f"{sd.motion.skeleton}: {note}")
        ts.update(res.timings)
        t0 = time.perf_counter()
        metrics = evaluate(sd.motion.positions, res.world[:, :, 3, :3], res.bones, obst,
                           settings.body_radius, sd.motion.up, res.ground, sd.motion.times,
                           info.tcps, res.in_body)
        ts["metrics"] = time.perf_counter() - t0
        lat = res.solves[0].lattice if res.solves else None
        n_targets = int(sum(len(s.targets.index) for s in res.solves))
        n_fixed = int(sum(len(s.pinned) for s in res.solves)) + n_targets
        eff_out = {"cell_size_m": settings.cell_size, "body_radius_m": settings.body_radius,
                   "margin_m": settings.margin, "method": settings.method,
                   "max_iterations": settings.max_iterations, "solver": settings.solver}
        rep = {
            "skeleton": sd.motion.skeleton, "animation": sd.anim.path,
            "frames": sd.motion.n_frames, "joints": sd.motion.n_joints,
            "method": settings.method,
            "lattice": {"shape": list(lat.shape) if lat else [0, 0, 0],
                        "vertices": int(sum(s.lattice.n_vertices for s in res.solves)),
                        "cell_size_m": settings.cell_size, "targets": n_targets,
                        "fixed": n_fixed, "windows": len(res.solves)},
            "penetration_m": metrics["penetration_m"],
            "metrics": {k: v for k, v in metrics.items() if k != "penetration_m"},
            "iterations": res.iterations,
            "settings": eff_out,
            "notes": list(res.notes),
            "timings_s": {k: round(v, 4) for k, v in ts.items()},
        }
        reports.append(rep)
        skeletons.append(sd)
        results.append(res)
        obstacle_sets.append((obst, settings))
        digests[sd.motion.skeleton] = _digest(sd, obst)
        effective[sd.motion.skeleton] = eff_out
        b, a = metrics["penetration_m"]["before"], metrics["penetration_m"]["after"]
        if b["max"] <= 0:
            info_cb(f"{sd.motion.skeleton}: no obstacle touches the body; motion left unchanged")
        else:
            info_cb(f"{sd.motion.skeleton}: {sd.motion.n_frames} frames, penetration max "
                    f"{b['max'] * 100:.1f} -> {a['max'] * 100:.1f} cm, sum {b['sum']:.3f} -> "
                    f"{a['sum']:.3f} m over {b['frames']} -> {a['frames']} frames")

    t0 = time.perf_counter()
    custom = {"usdlattice": {"version": __version__,
                             "settings": json.dumps(effective, sort_keys=True),
                             "sources": json.dumps(sorted(_rel_ids(info.layer_ids, out_dir))),
                             "digest": json.dumps(digests, sort_keys=True)}}
    anim_layer = write.build_anim_layer(info, skeletons, results, dict(custom, role="anim"))
    lat_layer = write.build_lattice_layer(info, skeletons, results, dict(custom, role="lattice"))
    root_layer = write.build_root_layer(info, paths, dict(custom, role="root"))
    write.check_out_dir(out_dir, sources)
    if progress is not None:
        progress("write", 0, 3)
    write.commit_layers({paths.lattice: lat_layer, paths.anim: anim_layer, paths.root: root_layer},
                        sources)
    timings["write"] = time.perf_counter() - t0
    report = {"usdlattice": __version__, "source": opts.stage,
              "outputs": {"lattice": paths.lattice, "anim": paths.anim, "root": paths.root},
              "skeletons": reports, "warnings": [], "timings_s": {}}
    if opts.render or opts.movie:
        t0 = time.perf_counter()
        report["renders"] = _render(opts, info, skeletons, results, obstacle_sets, paths, out_dir)
        timings["render"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    report["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
    report["usd_diagnostics"] = len(diags)
    if opts.report:
        _write_report(opts.report, report)
    return report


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
    try:
        os.makedirs(d, exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=2, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"--report {path}: cannot write ({exc.strerror})") from None


def qa_data(sd, res, obstacles_centers, obstacles_radii, settings_body_radius, tcps, title=""):
    """Assemble :class:`usdlattice.types.QAData` for the renderers."""
    from .types import QAData

    sol = res.solves[0]
    V = sol.lattice.vertices()
    return QAData(times=sd.motion.times, tcps=tcps, up=sd.motion.up, parents=sd.motion.parents,
                  bones=res.bones, body_radius=settings_body_radius, source=sd.motion.positions,
                  result=res.world[:, :, 3, :3], centers=obstacles_centers, radii=obstacles_radii,
                  pen_before=res.pen_before.max(axis=1) if res.pen_before.size else
                  np.zeros(sd.motion.n_frames),
                  pen_after=res.pen_after.max(axis=1) if res.pen_after.size else
                  np.zeros(sd.motion.n_frames),
                  ground=res.ground, lattice_shape=sol.lattice.shape, lattice_rest=V,
                  lattice_deformed=sol.U, constraint_rest=V[sol.targets.index],
                  constraint_target=sol.targets.position, pinned=V[sol.pinned], title=title)


def _render(opts, info, skeletons, results, obstacle_sets, paths, out_dir):
    from . import plot, render

    stem = os.path.basename(paths.root)[: -len(".deformed.usda")]
    out = {}
    for k, (sd, res, (obst, st)) in enumerate(zip(skeletons, results, obstacle_sets)):
        suffix = "" if k == 0 else f".{k}"
        qa = qa_data(sd, res, obst.centers, obst.radii, st.body_radius,
                     info.tcps, title=f"{stem}  {sd.motion.skeleton}")
        sheet = os.path.join(out_dir, f"{stem}{suffix}.qa.png")
        pen = os.path.join(out_dir, f"{stem}{suffix}.penetration.png")
        render.contact_sheet(qa, sheet)
        plot.penetration_plot(qa, pen)
        out[sd.motion.skeleton] = {"sheet": sheet, "plot": pen}
        if opts.movie:
            movie = opts.movie if k == 0 else opts.movie.replace(".", f"{suffix}.", 1)
            render.movie(qa, movie)
            out[sd.motion.skeleton]["movie"] = movie
    return out


__all__ = ["Options", "run", "qa_data", "asdict"]
