"""New pins on a cached ARAP factor (usdlattice/solve/lowrank.py): the same deformation
as a fresh factorisation, to solver tolerance."""
from __future__ import annotations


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


def test_default_method_window_updates_instead_of_refactorising(monkeypatch):
    """A time window of the default method whose second iteration pins new lattice
    vertices (a correction lands on cells without a target): with the low-rank update it
    is factorised once (twice without), and its lattice deforms the same."""
    import usdlattice.methods.default as D
    from usdlattice.methods import Settings

    rng = np.random.default_rng(3)
    F, J = 6, 5
    P = np.zeros((F, J, 3))
    P[..., 1] = np.linspace(0.0, 1.6, J)[None, :]          # a standing column of joints
    P[..., 0] = 0.02 * rng.normal(size=(F, J))
    settings = Settings(cell_size=0.2, body_radius=0.08)
    out = {}
    for low in (True, False):
        monkeypatch.setattr(D, "LOW_RANK", low)
        win = D._Window(np.arange(F), P, np.ones(J, bool), settings, 1, 0.0)
        V = win.lat.vertices()
        inner = np.flatnonzero((V[:, 1] > 0.5) & (V[:, 1] < 1.3))
        for corners in (inner[:4], inner[4:10]):               # the second set is new
            win.begin()
            win.add(corners, np.array([0.05, 0.0, 0.02]))
            assert win.commit()
            win.solve()
        out[low] = win
    a, b = out[True], out[False]
    assert (b.factorisations, b.updates) == (2, 0)
    assert (a.factorisations, a.updates) == (1, 1)
    assert float(np.abs(a.U - a.V).max()) > 0.02               # the lattice did deform
    assert float(np.abs(a.U - b.U).max()) <= 1e-9
