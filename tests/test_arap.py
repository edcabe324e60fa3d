"""GridArap (solver="ours") against libigl and on exact cases."""
import numpy as np
import pytest

import usdlattice.solve.arap_grid as arap_grid
import usdlattice.solve.factor as factor
from usdlattice.solve.arap import IglArap, precompute
from usdlattice.solve import polar as polar_mod
from usdlattice.solve.arap_grid import GridArap
from usdlattice.solve.polar import polar
from usdlattice.solve.lattice import Lattice


def _lattice(shape):
    return Lattice(origin=np.zeros(3), h=0.1, shape=shape, up=1)


def _pull_setup(lat, n_pull, seed, amount=(0.1, 0.3)):
    """Bottom layer pinned, a few interior vertices pulled 0.1-0.3 m."""
    V = lat.vertices()
    rng = np.random.default_rng(seed)
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in lat.shape], indexing="ij"),
                   axis=-1).reshape(-1, 3)
    interior = np.flatnonzero(np.all((ijk > 0) & (ijk < np.asarray(lat.shape) - 1), axis=1))
    pull = rng.choice(interior, n_pull, replace=False)
    d = rng.normal(size=(n_pull, 3))
    d *= (rng.uniform(*amount, size=n_pull) / np.linalg.norm(d, axis=1))[:, None]
    fixed = np.concatenate([lat.bottom(), pull])
    bc = np.concatenate([V[lat.bottom()], V[pull] + d])
    return V, fixed, bc


@pytest.mark.parametrize("shape,n_pull,seed", [((5, 6, 7), 3, 0), ((8, 10, 6), 5, 1),
                                               ((6, 9, 5), 4, 2)])
def test_agrees_with_igl(shape, n_pull, seed):
    lat = _lattice(shape)
    V, fixed, bc = _pull_setup(lat, n_pull, seed)
    T = lat.tets()
    U_igl = IglArap(V, T, fixed, 10).solve(bc)
    U_ours = precompute(V, T, fixed, solver="ours", iterations=10).solve(bc)
    size = np.linalg.norm(V.max(0) - V.min(0))
    err = np.linalg.norm(U_ours - U_igl, axis=1).max()
    moved = np.linalg.norm(U_igl - V, axis=1).max()
    assert moved > 0.1  # the case is not trivial
    assert err < 1e-4 * size, (err, size)  # ~1e-6 in practice (libigl's float32 SVD)
    np.testing.assert_array_equal(U_ours[fixed], bc)


def test_agrees_with_igl_warm_start():
    lat = _lattice((6, 7, 5))
    V, fixed, bc = _pull_setup(lat, 3, 3)
    T = lat.tets()
    U0 = V + 0.02 * np.sin(V * 7.0)
    U_igl = IglArap(V, T, fixed, 4).solve(bc, U0)
    U_ours = GridArap(V, T, fixed, 4).solve(bc, U0)
    size = np.linalg.norm(V.max(0) - V.min(0))
    assert np.linalg.norm(U_ours - U_igl, axis=1).max() < 1e-4 * size


def test_rest_pose_stays():
    lat = _lattice((6, 8, 7))
    V = lat.vertices()
    rng = np.random.default_rng(4)
    fixed = np.unique(np.concatenate([lat.bottom(), rng.choice(len(V), 10, replace=False)]))
    U = GridArap(V, lat.tets(), fixed, 10).solve(V[fixed])
    assert np.abs(U - V).max() < 1e-9


def _rigid(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return R, rng.normal(size=3)


@pytest.mark.parametrize("seed", [0, 1])
def test_rigid_motion_is_reproduced(seed):
    # ARAP from a cold start needs many iterations to undo a large rotation (libigl
    # alike), so start from the moved pose: a rigid motion must be a fixed point.
    lat = _lattice((7, 6, 8))
    V = lat.vertices()
    R, t = _rigid(seed)
    rng = np.random.default_rng(seed + 10)
    fixed = np.unique(np.concatenate([lat.bottom(), rng.choice(len(V), 6, replace=False)]))
    moved = V @ R.T + t
    U = GridArap(V, lat.tets(), fixed, 10).solve(moved[fixed], U0=moved)
    assert np.abs(U - moved).max() < 1e-6


def test_translation_is_a_fixed_point():
    # translating the constraints and the guess moves nothing else
    lat = _lattice((5, 5, 5))
    V = lat.vertices()
    t = np.array([0.3, -0.2, 0.5])
    fixed = np.arange(len(V))[::2]
    U = GridArap(V, lat.tets(), fixed, 10).solve(V[fixed] + t, U0=V + t)
    assert np.abs(U - V - t).max() < 1e-9


def test_rigid_motion_of_a_deformation():
    # rotating and translating the constraints and the initial guess moves the
    # whole result rigidly (the local step is rotation-equivariant)
    lat = _lattice((6, 7, 5))
    V, fixed, bc = _pull_setup(lat, 4, 8)
    R, t = _rigid(3)
    solver = GridArap(V, lat.tets(), fixed, 10)
    U = solver.solve(bc)
    U_moved = solver.solve(bc @ R.T + t, U0=V @ R.T + t)
    assert np.abs(U_moved - (U @ R.T + t)).max() < 1e-6


def test_deterministic():
    lat = _lattice((8, 10, 6))
    V, fixed, bc = _pull_setup(lat, 5, 5)
    solver = GridArap(V, lat.tets(), fixed, 10)
    a = solver.solve(bc)
    b = solver.solve(bc)
    c = GridArap(V, lat.tets(), fixed, 10).solve(bc)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)


def test_polar_matches_svd_with_reflections():
    rng = np.random.default_rng(6)
    F = np.concatenate([np.eye(3) + 0.3 * rng.normal(size=(500, 3, 3)),
                        rng.normal(size=(500, 3, 3)),  # about half are flipped
                        np.zeros((1, 3, 3))[:, :, :] + np.diag([1.0, 1.0, 0.0])])
    R = polar(F)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    # maximiser of trace(R^T F) over rotations: R^T F is symmetric with the
    # smallest eigenvalue carrying the sign of det F
    # (single precision, like libigl's fit_rotations)
    S = R.transpose(0, 2, 1) @ F
    np.testing.assert_allclose(S, S.transpose(0, 2, 1), atol=1e-5)
    ev = np.linalg.eigvalsh(0.5 * (S + S.transpose(0, 2, 1)))
    assert np.all(ev[:, 1:] >= -1e-5)
    U, _, Vt = np.linalg.svd(F)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    np.testing.assert_allclose(R, U @ Vt, atol=1e-5)


def test_non_grid_mesh_falls_back():
    # a perturbed lattice is not a grid: the SuperLU path must still match igl
    lat = _lattice((5, 5, 6))
    V, fixed, bc = _pull_setup(lat, 2, 7)
    rng = np.random.default_rng(7)
    Vp = V + 0.01 * rng.uniform(-1, 1, V.shape)
    bc = bc - V[fixed] + Vp[fixed]
    T = lat.tets()
    U_igl = IglArap(Vp, T, fixed, 10).solve(bc)
    U_ours = GridArap(Vp, T, fixed, 10).solve(bc)
    size = np.linalg.norm(V.max(0) - V.min(0))
    assert np.linalg.norm(U_ours - U_igl, axis=1).max() < 1e-4 * size


def _max_dev(U, U_ref, V):
    return np.linalg.norm(U - U_ref, axis=1).max() / np.linalg.norm(V.max(0) - V.min(0))


def _kind(solver):
    return type(solver._local).__name__, type(solver._solver).__name__


@pytest.mark.parametrize("band_flops,kind", [(1e30, "Banded"), (0, "Refined")])
def test_band_and_nested_dissection_agree_with_igl(monkeypatch, band_flops, kind):
    # small lattices take the banded factor; force the nested dissection (single
    # precision factor + refinement) on the same case
    monkeypatch.setattr(arap_grid, "BAND_FLOPS", band_flops)
    lat = _lattice((9, 11, 8))
    V, fixed, bc = _pull_setup(lat, 5, 11)
    T = lat.tets()
    solver = GridArap(V, T, fixed, 10)
    assert _kind(solver) == ("_KuhnLocal", kind)
    U_igl = IglArap(V, T, fixed, 10).solve(bc)
    assert _max_dev(solver.solve(bc), U_igl, V) < 1e-4
    # warm start, fewer iterations (as the default method re-solves)
    U0 = U_igl + 0.01 * np.sin(3.0 * V)
    solver.iterations = 4
    U_igl4 = IglArap(V, T, fixed, 4).solve(bc, U0)
    assert _max_dev(solver.solve(bc, U0), U_igl4, V) < 1e-4


def test_double_precision_fallback(monkeypatch):
    # a single-precision factor found too inaccurate is redone in double precision
    monkeypatch.setattr(arap_grid, "BAND_FLOPS", 0)
    monkeypatch.setattr(arap_grid, "CHECK_EXTENT", 0)
    monkeypatch.setattr(factor, "REFINE_TOL", 0.0)
    lat = _lattice((8, 9, 7))
    V, fixed, bc = _pull_setup(lat, 4, 12)
    T = lat.tets()
    solver = GridArap(V, T, fixed, 10)
    assert solver._solver.dtype == np.float64
    assert _max_dev(solver.solve(bc), IglArap(V, T, fixed, 10).solve(bc), V) < 1e-4


def test_uneven_spacing_agrees_with_igl():
    # a Kuhn lattice of boxes (not cubes): per-axis scaling of the gradients
    lat = _lattice((7, 8, 6))
    V0, fixed, bc0 = _pull_setup(lat, 4, 13)
    scale = np.array([1.0, 1.6, 0.7])
    V, bc = V0 * scale, bc0 * scale
    T = lat.tets()
    solver = GridArap(V, T, fixed, 10)
    assert _kind(solver)[0] == "_KuhnLocal"
    assert not solver._local.uniform
    assert _max_dev(solver.solve(bc), IglArap(V, T, fixed, 10).solve(bc), V) < 1e-4


def test_permuted_vertices_take_the_general_grid_path():
    # vertices not in C order: no stencil shortcut, but still the grid Cholesky
    lat = _lattice((6, 7, 8))
    V0, fixed0, bc = _pull_setup(lat, 4, 14)
    rng = np.random.default_rng(14)
    perm = rng.permutation(len(V0))   # new index -> old index
    inv = np.argsort(perm)
    V = V0[perm]
    T = inv[lat.tets()]
    fixed = inv[fixed0]
    solver = GridArap(V, T, fixed, 10)
    assert _kind(solver) == ("_SparseLocal", "Refined")
    U = solver.solve(bc)
    U_igl = IglArap(V, T, fixed, 10).solve(bc)
    assert _max_dev(U, U_igl, V) < 1e-4


def test_other_tet_split_takes_the_general_path():
    # the same grid split along the other diagonal is not the Kuhn split
    lat = _lattice((6, 6, 7))
    V, fixed, bc = _pull_setup(lat, 3, 15)
    T = lat.tets()
    # mirror x: corner (i, j, k) -> (nx-1-i, j, k); still a valid tetrahedrisation
    nx, ny, nz = lat.shape
    ijk = np.stack(np.unravel_index(np.arange(len(V)), lat.shape), axis=1)
    mirror = np.ravel_multi_index((nx - 1 - ijk[:, 0], ijk[:, 1], ijk[:, 2]), lat.shape)
    T2 = mirror[T]
    assert arap_grid._kuhn_grid(V, T2) is None
    solver = GridArap(V, T2, fixed, 10)
    assert _kind(solver)[0] == "_SparseLocal"
    assert _max_dev(solver.solve(bc), IglArap(V, T2, fixed, 10).solve(bc), V) < 1e-4


def test_nothing_fixed_is_refused():
    lat = _lattice((4, 4, 4))
    with pytest.raises(np.linalg.LinAlgError):
        GridArap(lat.vertices(), lat.tets(), np.zeros(0, dtype=np.int64), 10)


def test_polar32_flipped_and_slow_matrices():
    # the single-precision polar used by the solver: chunks, Newton tail, SVD
    rng = np.random.default_rng(16)
    n = 3 * polar_mod.POLAR_CHUNK + 17
    F = np.eye(3) + 0.2 * rng.normal(size=(n, 3, 3))
    F[::97] = rng.normal(size=F[::97].shape)                  # some flipped
    F[5] = np.diag([1.0, 1e-6, 1e-7])                        # nearly singular
    F[7] = np.diag([1e3, 1.0, 1e-3]) @ F[7]                  # badly conditioned
    X = np.ascontiguousarray(F.transpose(1, 2, 0), dtype=np.float32)
    polar_mod.polar32(X, polar_mod.polar_work(n))
    R = X.transpose(2, 0, 1).astype(np.float64)
    U, _, Vt = np.linalg.svd(F)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    np.testing.assert_allclose(R, U @ Vt, atol=2e-5)
