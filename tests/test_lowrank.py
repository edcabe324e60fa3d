"""New pins on a cached ARAP factor (usdlattice/solve/lowrank.py): the same deformation
as a fresh factorisation, to solver tolerance."""
from __future__ import annotations

import json

import numpy as np
import pytest

from usdlattice.solve.arap_grid import GridArap
from usdlattice.solve.lattice import build
from usdlattice.solve.lowrank import MorePinned


@pytest.mark.parametrize("size,tol", [((0.8, 1.6, 0.6), 1e-12),   # band Cholesky (double)
                                      ((2.5, 2.0, 3.0), 1e-6)])   # grid Cholesky (single + refinement)
def test_more_pins_match_a_fresh_factor(size, tol):
    lat = build(np.zeros(3), np.array(size), 0.1, 1, 0.0, pad=0.0, max_vertices=10 ** 6)
    V = lat.vertices()
    rng = np.random.default_rng(0)
    bottom = lat.bottom()
    free = np.setdiff1d(np.arange(len(V)), bottom)
    t1 = rng.choice(free, 8, replace=False)
    t2 = rng.choice(np.setdiff1d(free, t1), 12, replace=False)
    base = GridArap.on_lattice(lat, np.r_[t1, bottom])
    # new targets first, as the default method orders its fixed set (targets, then pins)
    fixed = np.r_[t1, t2, bottom]
    upd, fresh = MorePinned(base, fixed), GridArap.on_lattice(lat, fixed)
    bc = V[fixed].copy()
    bc[:20] += rng.normal(scale=0.1, size=(20, 3))
    for it in (10, 2):
        upd.iterations = fresh.iterations = it
        a, b = upd.solve(bc), fresh.solve(bc)
        moved = float(np.abs(b - V).max())
        assert moved > 0.05
        assert np.abs(a[fixed] - bc).max() <= 1e-12
        assert np.abs(a - b).max() <= tol * max(size)


def test_same_set_in_another_order_reuses_the_factor():
    lat = build(np.zeros(3), np.array((0.6, 1.0, 0.6)), 0.1, 1, 0.0, pad=0.0)
    V = lat.vertices()
    bottom = lat.bottom()
    t = np.array([int(bottom[3]), len(V) - 1])          # a bottom pin becomes a target
    base = GridArap.on_lattice(lat, np.r_[t[1:], bottom])
    fixed = np.r_[t, np.setdiff1d(bottom, t)]
    assert MorePinned.applies(base, fixed)
    bc = V[fixed] + np.r_[[[0.0, 0.05, 0.0], [0.1, 0.0, 0.0]], np.zeros((len(fixed) - 2, 3))]
    np.testing.assert_allclose(MorePinned(base, fixed).solve(bc),
                               GridArap.on_lattice(lat, fixed).solve(bc), atol=1e-12)
    assert not MorePinned.applies(base, fixed[2:])        # a fixed vertex freed: refactor


def test_default_method_updates_instead_of_refactorising(tmp_path, monkeypatch):
    """The spinning kick with a sphere at its knee (a stress case): one of its
    windows' fixed sets changes at an iteration; with the low-rank update it is
    factorised once (twice before), and the joints are the same."""
    from helpers import SHARED, have_shared, read_world
    if not have_shared():
        pytest.skip(f"real test data not found at {SHARED.resolve()}")
    import test_shots as T
    import usdlattice.methods.default as D
    from usdlattice.cli import main

    shot = T._beside(tmp_path, "bandai_kick_spin.usda", "LowerLeg_L", 0.12, radius=0.2)
    out = {}
    for low in (True, False):
        monkeypatch.setattr(D, "LOW_RANK", low)
        o = tmp_path / f"o{low}"
        assert main(["apply", str(shot), "--out", str(o), "--report", str(o / "r.json"),
                     "--quiet", "--jobs", "1", "--max-iterations", "4"]) == 0
        out[low] = (json.loads((o / "r.json").read_text())["skeletons"][0]["arap"],
                    read_world(o / f"{shot.stem}.deformed.usda")[0])
    (a, Pa), (b, Pb) = out[True], out[False]
    assert b["factorisations"] == 2 and b["low_rank_updates"] == 0
    assert a["factorisations"] == 1 and a["low_rank_updates"] == 1
    assert np.abs(Pa - Pb).max() <= 1e-6
