"""The fast solver changes nothing visible: ``apply --solver ours`` against libigl.

On every shared shot (skipped when ../shared/data is absent) and with both
methods, the joint positions read back from ``STEM.deformed.usda`` must agree
between ``--solver ours`` and ``--solver igl`` within 1% of the lattice size (the
ARAP agreement tolerance; in practice the difference is ~1e-6 of it: libigl's
single-precision rotation fitting). The differences are printed (``pytest -s``)
and written to ``speed_equivalence.json`` in the test's temporary folder.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from usdlattice.cli import main

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SHOTS = sorted((SHARED / "shots").glob("*.usda")) if SHARED.is_dir() else []
pytestmark = pytest.mark.skipif(not SHOTS, reason="../shared/data is absent: no real shots to run")

METHODS = ("default", "paper")
#: Allowed joint-position difference, as a fraction of the lattice diagonal.
REL_TOL = 0.01


def _apply(shot, out, solver, method):
    report = out / "report.json"
    rc = main(["apply", str(shot), "--out", str(out), "--report", str(report), "--quiet",
               "--solver", solver, "--method", method])
    assert rc == 0
    return json.loads(report.read_text())


def _positions(report):
    """Joint positions (F,J,3), meters, read back from the written root layer."""
    from usdlattice.usd import read

    root = report["outputs"]["root"]
    stage = read.open_stage(root)
    info = read.stage_info(stage, root)
    (sk, an), = read.select_skeletons(stage, root)
    return read.read_skeleton(stage, info, sk, an).motion.positions


def _lattice_size(report):
    """Diagonal of the (largest) lattice, meters."""
    lat = report["skeletons"][0]["lattice"]
    shape = np.asarray(lat["shape"], dtype=float)
    return float(lat["cell_size_m"] * np.linalg.norm(shape - 1))


@pytest.fixture(scope="module")
def differences(tmp_path_factory):
    base = tmp_path_factory.mktemp("speed_equivalence")
    out = {}
    for shot in SHOTS:
        for method in METHODS:
            reps = {s: _apply(shot, base / f"{shot.stem}.{method}.{s}", s, method)
                    for s in ("igl", "ours")}
            P_igl, P_ours = _positions(reps["igl"]), _positions(reps["ours"])
            d = float(np.linalg.norm(P_ours - P_igl, axis=-1).max())
            size = _lattice_size(reps["igl"])
            out[(shot.stem, method)] = {"max_m": d, "lattice_m": size, "relative": d / size}
    summary = {f"{k[0]} {k[1]}": v for k, v in out.items()}
    (base / "speed_equivalence.json").write_text(json.dumps(summary, indent=1))
    print("\nours vs igl, max joint-position difference:")
    for k, v in summary.items():
        print(f"  {k:32s} {v['max_m']:.2e} m = {v['relative']:.1e} of the lattice size")
    return out


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("shot", [s.stem for s in SHOTS])
def test_ours_matches_igl(differences, shot, method):
    d = differences[(shot, method)]
    assert d["relative"] < REL_TOL, d
