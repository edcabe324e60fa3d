"""GridArap (solver="ours") against libigl and on exact cases."""
import numpy as np
import pytest

from usdlattice.arap import IglArap, precompute
from usdlattice.arap_grid import GridArap, polar
from usdlattice.lattice import Lattice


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
    assert err < 0.01 * size, (err, size)
    np.testing.assert_array_equal(U_ours[fixed], bc)


def test_agrees_with_igl_warm_start():
    lat = _lattice((6, 7, 5))
    V, fixed, bc = _pull_setup(lat, 3, 3)
    T = lat.tets()
    U0 = V + 0.02 * np.sin(V * 7.0)
    U_igl = IglArap(V, T, fixed, 4).solve(bc, U0)
    U_ours = GridArap(V, T, fixed, 4).solve(bc, U0)
    size = np.linalg.norm(V.max(0) - V.min(0))
    assert np.linalg.norm(U_ours - U_igl, axis=1).max() < 0.01 * size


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
    assert np.linalg.norm(U_ours - U_igl, axis=1).max() < 0.01 * size
