"""usdlattice: lattice-guided collision avoidance for baked UsdSkel animation.

Commands:
  apply STAGE      deform the skeletons of STAGE so their bodies clear the obstacles,
                   and write STEM.lattice.usda, STEM.anim.usda and STEM.deformed.usda
  batch SHOT...     apply to many shots, on this machine's cores or a Dask cluster
                   (--scheduler); up-to-date shots are skipped
  evaluate SOURCE RESULT
                   compare a result stage against its source (penetration, foot slip,
                   idle displacement, acceleration ratio, bone lengths), in meters
  render STAGE     render a QA contact sheet of any stage usdlattice reads or wrote

Exit status: 0 on success, 1 on a problem with the input (one line on stderr
starting "usdlattice: error:"), 2 on a usage error.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import warnings

from . import __version__
from . import constants as K
from .errors import UsdLatticeError


def _lengths(allow_zero: bool):
    """An argparse type for a length in meters: positive, or also zero."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number of meters") from None
        if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
            what = "zero or a positive" if allow_zero else "a positive"
            raise argparse.ArgumentTypeError(f"{text!r} must be {what} number of meters")
        return v
    return parse


_meters = _lengths(allow_zero=False)
_nonneg_meters = _lengths(allow_zero=True)


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must not be negative")
    return v


def _positive_count(text: str) -> int:
    v = _count(text)
    if v == 0:
        raise argparse.ArgumentTypeError("must be at least 1")
    return v


APPLY_HELP = """\
Deform every Skeleton with a bound SkelAnimation (or those named by --skeleton) so
that its body - the meshes bound to it as UsdSkel skins them, or, without any (or with
--body capsules), capsules of --body-radius around the rigid bones - clears every
UsdGeom.Sphere on the stage, and every Cube, Cylinder or Capsule with
usdlattice:enabled = true (or only those under --obstacles). Writes, in --out
(default: the stage's folder), STEM.lattice.usda (the lattice, as guide meshes),
STEM.anim.usda (over specs for each SkelAnimation) and STEM.deformed.usda (a root
layer that sublayers both over the untouched source). The source is never written.
"""


def _rom_margin(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}") from None
    if not (v >= 0 and v <= 180):
        raise argparse.ArgumentTypeError(f"must be between 0 and 180 degrees, got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="usdlattice", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"usdlattice {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    a = sub.add_parser("apply", help="deform a stage's skeletons to clear its obstacles",
                       description=APPLY_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("stage", metavar="STAGE", help="a .usda, .usdc or .usdz stage")
    a.add_argument("--out", metavar="DIR", help="output folder (default: STAGE's folder)")
    a.add_argument("--skeleton", metavar="PRIM_PATH", nargs="+", action="extend", dest="skeletons",
                   help="Skeleton prims to deform (default: every Skeleton with a bound animation)")
    a.add_argument("--obstacles", metavar="PRIM_PATH", nargs="+", action="extend",
                   help="only obstacles under these prims count (default: every Sphere, "
                        "and shapes with usdlattice:enabled = true)")
    a.add_argument("--obstacle-skeleton", metavar="PRIM_PATH", nargs="+", action="extend",
                   dest="obstacle_skeletons",
                   help="other skeletons whose bones are moving capsule obstacles")
    a.add_argument("--cell-size", metavar="METERS", type=_meters,
                   help=f"lattice cell edge in meters (default {K.CELL_SIZE}; in proportion "
                        "for a toy or a giant)")
    a.add_argument("--body-radius", metavar="METERS", type=_meters,
                   help=f"capsule radius around the bones in meters (default {K.BODY_RADIUS}; "
                        "in proportion for a toy or a giant)")
    a.add_argument("--body", choices=["skin", "capsules"],
                   help="the body that must clear the obstacles: the bound, skinned meshes "
                        "(default when there are any) or capsules of --body-radius")
    a.add_argument("--margin", metavar="METERS", type=_nonneg_meters,
                   help=f"extra clearance in meters (default {K.MARGIN}; default method only)")
    a.add_argument("--method", choices=["default", "paper"],
                   help="'paper': the single pass of Oshita 2017; 'default' (default): windowed, "
                        "iterated until clear, feet kept")
    a.add_argument("--max-iterations", metavar="N", type=_positive_count,
                   help=f"avoidance iterations of the default method (default {K.MAX_ITERATIONS})")
    a.add_argument("--rom-margin", metavar="DEG", type=_rom_margin,
                   help="widening of the clip's own range of motion, degrees (default "
                        f"{K.ROM_MARGIN_DEG:g}; default method)")
    a.add_argument("--solver", choices=["ours", "igl"], default="ours",
                   help="ARAP backend: our regular-grid solver (default) or libigl (reference)")
    a.add_argument("--max-vertices", metavar="N", type=_positive_count, default=K.MAX_VERTICES,
                   help=f"refuse lattices larger than this (default {K.MAX_VERTICES})")
    a.add_argument("--jobs", metavar="N", type=_positive_count, default=0,
                   help="worker processes for the default method's time windows (default: one "
                        "per available core); the output does not depend on it")
    a.add_argument("--ground", metavar="PRIM_PATH",
                   help="a UsdGeom.Mesh used as the ground (default: the lowest joint height)")
    a.add_argument("--report", metavar="FILE.json", help="write a JSON report")
    a.add_argument("--render", action="store_true",
                   help="also write STEM.qa.png (contact sheet) and STEM.penetration.png")
    a.add_argument("--movie", metavar="FILE.gif", help="also write a before/after animation")
    a.add_argument("--force", action="store_true",
                   help="deform a stage that already contains usdlattice output")
    a.add_argument("--quiet", action="store_true",
                   help="no progress bar and no list of written files; one summary line per "
                        "skeleton, warnings and errors still print")
    a.add_argument("--debug", action="store_true", help="show tracebacks")

    from .cli_batch import add_parser as add_batch_parser

    add_batch_parser(sub, a, _positive_count)

    e = sub.add_parser("evaluate", help="compare a result stage against its source")
    e.add_argument("source", metavar="SOURCE")
    e.add_argument("result", metavar="RESULT")
    e.add_argument("--skeleton", metavar="PRIM_PATH", nargs="+", action="extend", dest="skeletons")
    e.add_argument("--obstacles", metavar="PRIM_PATH", nargs="+", action="extend")
    e.add_argument("--body-radius", metavar="METERS", type=_meters,
                   help="capsule radius in meters (default: the one apply recorded in the "
                        f"result's layers, else apply's default: {K.BODY_RADIUS} for a "
                        "person, in proportion for a toy or a giant)")
    e.add_argument("--rom-margin", metavar="DEG", type=_rom_margin,
                   help="widening of the source's range of motion, degrees (default: the one "
                        f"apply recorded in the result's layers, else {K.ROM_MARGIN_DEG:g})")
    e.add_argument("--json", action="store_true", help="print JSON instead of a table")
    e.add_argument("--debug", action="store_true", help="show tracebacks")

    r = sub.add_parser("render", help="render a QA contact sheet of a stage")
    r.add_argument("stage", metavar="STAGE_OR_DEFORMED")
    r.add_argument("--out", metavar="FILE.png", required=True)
    r.add_argument("--frame", metavar="T", type=float, nargs="+", action="extend", dest="frames")
    r.add_argument("--skeleton", metavar="PRIM_PATH")
    r.add_argument("--body-radius", metavar="METERS", type=_meters,
                   help="capsule radius in meters (default: the one apply recorded in the "
                        f"result's layers, else apply's default: {K.BODY_RADIUS} for a "
                        "person, in proportion for a toy or a giant)")
    r.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


class _Progress:
    """tqdm bars on a terminal; nothing otherwise."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar = None
        self.stage = None

    def __call__(self, stage, done, total):
        if not self.enabled:
            return
        if stage != self.stage:
            self.close()
            from tqdm import tqdm

            self.stage = stage
            self.bar = tqdm(total=total, desc=stage, leave=False, file=sys.stderr,
                            dynamic_ncols=True)
        if self.bar is not None:
            self.bar.n = done
            self.bar.refresh()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None
            self.stage = None


def _err(msg: str) -> None:
    msg = " ".join(str(msg).split())
    sys.stderr.write(f"usdlattice: error: {msg}\n")


def _cmd_apply(args) -> int:
    from .apply import Options, run

    opts = Options(stage=args.stage, out=args.out, skeletons=args.skeletons,
                   obstacles=args.obstacles, obstacle_skeletons=args.obstacle_skeletons,
                   cell_size=args.cell_size, body_radius=args.body_radius, body=args.body,
                   margin=args.margin,
                   method=args.method, max_iterations=args.max_iterations,
                   rom_margin=args.rom_margin, solver=args.solver,
                   max_vertices=args.max_vertices, jobs=args.jobs, ground=args.ground,
                   report=args.report,
                   force=args.force, render=args.render, movie=args.movie)
    bar = _Progress(enabled=not args.quiet and sys.stderr.isatty())
    warned = set()

    def warn(msg):
        if msg not in warned:
            warned.add(msg)
            bar.close()
            sys.stderr.write(f"usdlattice: warning: {msg}\n")

    summaries = []

    def info(msg):
        # one summary line per skeleton, printed once the layers are written (also with
        # --quiet: it replaces the bar); a failed run prints only its error line
        summaries.append(msg)

    try:
        try:
            report = run(opts, progress=bar, warn=warn, info_cb=info)
        except KeyboardInterrupt as exc:
            if not opts.extra.get("committed"):
                raise
            late = KeyboardInterrupt("interrupted after the layers were written; the renders "
                                     "or the report may be missing")
            late.signum = getattr(exc, "signum", signal.SIGINT)
            raise late from None
    finally:
        bar.close()
    for msg in summaries:
        sys.stderr.write(f"usdlattice: {msg}\n")
    if not args.quiet:
        o = report["outputs"]
        sys.stdout.write(f"wrote {o['root']}\n      {o['anim']}\n      {o['lattice']}\n")
        for skel, files in report.get("renders", {}).items():
            for kind, path in sorted(files.items()):
                sys.stdout.write(f"wrote {path}\n")
    return 0


def _cmd_batch(args) -> int:
    from .cli_batch import cmd_batch

    return cmd_batch(args)


def _cmd_evaluate(args) -> int:
    from usdlattice.qa.evaluate import evaluate_stages, format_table

    result = evaluate_stages(args.source, args.result, args.skeletons, args.obstacles,
                             args.body_radius, args.rom_margin)
    for w in result["warnings"]:
        sys.stderr.write(f"usdlattice: warning: {w}\n")
    if args.json:
        sys.stdout.write(json.dumps(result, indent=2, sort_keys=True) + "\n")
    else:
        sys.stdout.write(format_table(result))
    return 0


def _cmd_render(args) -> int:
    from usdlattice.errors import OutputError
    from usdlattice.qa.evaluate import render_stage

    if os.path.isdir(args.out):
        raise OutputError(f"--out {args.out}: is a folder; give a file name such as sheet.png")
    if os.path.splitext(args.out)[1].lower() != ".png":
        raise OutputError(f"--out {args.out}: the contact sheet is a PNG; name it FILE.png")
    render_stage(args.stage, args.out, args.frames, args.skeleton, args.body_radius)
    sys.stdout.write(f"wrote {args.out}\n")
    return 0


def main(argv=None) -> int:
    """Entry point of the ``usdlattice`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = getattr(args, "debug", False) or os.environ.get("USDLATTICE_DEBUG") == "1"
    commands = {"apply": _cmd_apply, "evaluate": _cmd_evaluate, "render": _cmd_render,
                "batch": _cmd_batch}
    if args.command not in commands:
        parser.error("unknown command")
    usd_diags = []
    try:
        with _guarded(debug, usd_diags):
            code = commands[args.command](args)
        if usd_diags and not debug:
            from usdlattice.usd.read import _squash

            sys.stderr.write(f"usdlattice: warning: USD reported {len(usd_diags)} diagnostic "
                             f"line(s), the first: {_squash(usd_diags[0])}; rerun with --debug "
                             "to see them\n")
        return code
    except UsdLatticeError as exc:
        if debug:
            raise
        _err(exc)
        return 1
    except KeyboardInterrupt as exc:
        _err(str(exc) or "interrupted; no output was changed")
        return 128 + int(getattr(exc, "signum", signal.SIGINT))
    except MemoryError:
        if debug:
            raise
        _err("out of memory; use a larger --cell-size or a lower --max-vertices")
        return 1
    except OSError as exc:
        if debug:
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        _err(f"{where}{exc.strerror or exc}")
        return 1
    except Exception as exc:  # noqa: BLE001 - last resort: never a traceback on a farm
        if debug:
            raise
        if type(exc).__name__ == "ErrorException" and type(exc).__module__.startswith("pxr"):
            # a USD failure the reading code did not anticipate: almost always the input
            from usdlattice.usd.read import _squash, _tf_detail

            _err(f"USD error ({_squash(_tf_detail(exc))}); check the stage, or rerun with "
                 "--debug and report it")
            return 1
        _err(f"internal error ({type(exc).__name__}: {exc}); rerun with --debug and report it")
        return 1


def _on_sigterm(signum, frame):
    exc = KeyboardInterrupt("interrupted by SIGTERM; no output was changed")
    exc.signum = int(signum)
    raise exc


@contextlib.contextmanager
def _guarded(debug: bool, usd_diags: list):
    """Run a command with USD's fd-2 diagnostics captured into ``usd_diags`` (unless
    ``debug``), Python warnings silenced (unless ``debug``) and SIGTERM turned into a
    clean interruption."""
    from usdlattice.usd.read import captured_diagnostics

    old = None
    try:
        if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            old = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        old = None
    try:
        with warnings.catch_warnings():
            if not debug:
                warnings.simplefilter("ignore")
            if debug:
                yield
            else:
                with captured_diagnostics(usd_diags):
                    yield
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
