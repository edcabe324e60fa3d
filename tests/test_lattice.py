"""Lattice, constraints and ARAP (libigl backend) without USD."""
import numpy as np
import pytest

from usdlattice.solve.arap import precompute
from usdlattice.solve.constraints import box_vertices, paper_targets
from usdlattice.errors import SettingsError
from usdlattice.solve.lattice import build, deform_points


def test_build_puts_bottom_layer_on_the_ground_and_covers_the_box():
    lo, hi = np.array([0.0, 0.3, -0.2]), np.array([1.0, 1.8, 0.4])
    lat = build(lo, hi, 0.1, 1, 0.0, pad=0.08)
    V = lat.vertices()
    assert np.isclose(V[:, 1].min(), 0.0)
    assert np.all(V.min(0)[[0, 2]] <= lo[[0, 2]] - 0.08 + 1e-9)
    assert np.all(V.max(0) >= hi + 0.08 - 1e-9)
    assert np.allclose(V[lat.bottom(), 1], 0.0)
    assert len(lat.bottom()) == lat.shape[0] * lat.shape[2]


def test_tets_tile_the_box_with_positive_volume():
    lat = build(np.zeros(3), np.array([0.3, 0.4, 0.2]), 0.1, 2, 0.0)
    V, T = lat.vertices(), lat.tets()
    a, b, c, d = (V[T[:, i]] for i in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6
    assert np.all(vol > 0)
    box = np.prod((np.asarray(lat.shape) - 1) * lat.h)
    assert np.isclose(vol.sum(), box)


def test_trilinear_map_is_exact_for_affine_deformations():
    lat = build(np.zeros(3), np.array([1.0, 1.0, 1.0]), 0.25, 1, 0.0)
    rng = np.random.default_rng(0)
    A = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    t = rng.normal(size=3)
    P = rng.uniform(-0.2, 1.2, size=(300, 3))  # also outside the grid (extrapolation)
    Q = deform_points(lat, lat.vertices() @ A.T + t, P)
    assert np.abs(Q - (P @ A.T + t)).max() < 1e-12


def test_max_vertices_guard_names_the_count_and_a_cell_size():
    with pytest.raises(SettingsError, match=r"would have \d+ vertices.*--cell-size"):
        build(np.zeros(3), np.array([10.0, 2.0, 10.0]), 0.01, 1, 0.0, max_vertices=10_000)


def test_box_vertices_are_inside_the_box():
    lat = build(np.zeros(3), np.ones(3), 0.1, 1, 0.0)
    lo, hi = np.array([0.22, 0.31, 0.05]), np.array([0.5, 0.52, 0.36])
    idx = box_vertices(lat, lo, hi)
    V = lat.vertices()
    inside = np.all((V >= lo - 1e-9) & (V <= hi + 1e-9), axis=1)
    assert set(idx.tolist()) == set(np.flatnonzero(inside).tolist())


def test_paper_targets_leave_the_sphere_along_the_motion_centre():
    # one vertical bone through a sphere
    P = np.array([[[0.5, 0.2, 0.5], [0.5, 1.2, 0.5]]])
    bones = np.array([[0, 1]])
    lat = build(np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.4, 1.0]), 0.1, 1, 0.0)
    centers = np.array([[[0.55, 0.7, 0.5]]])
    radii = np.array([[0.2]])
    c = np.array([0.2, 0.7, 0.5])
    tg = paper_targets(lat, P, bones, centers, radii, 0.08, c)
    assert len(tg.index) > 0
    V = lat.vertices()
    assert np.all(np.linalg.norm(V[tg.index] - centers[0, 0], axis=1) < 0.2)
    assert np.allclose(np.linalg.norm(tg.position - centers[0, 0], axis=1), 0.2, atol=1e-9)
    d = tg.position - V[tg.index]
    toward = c - V[tg.index]
    cos = np.einsum("ij,ij->i", d, toward) / np.linalg.norm(d, axis=1) / np.linalg.norm(toward, axis=1)
    assert np.allclose(cos, 1.0, atol=1e-9)


def test_igl_arap_pinned_rest_stays_and_meets_constraints():
    lat = build(np.zeros(3), np.array([0.5, 0.6, 0.4]), 0.1, 1, 0.0)
    V, T = lat.vertices(), lat.tets()
    b = lat.bottom()
    top = np.flatnonzero(np.isclose(V[:, 1], V[:, 1].max()))[:3]
    fixed = np.concatenate([b, top])
    s = precompute(V, T, fixed, solver="igl")
    U = s.solve(V[fixed])
    assert np.abs(U - V).max() < 1e-6  # libigl solves iteratively; 1e-6 m is far below a cell
    bc = V[fixed].copy()
    bc[len(b):, 0] += 0.1
    U = s.solve(bc)
    assert np.allclose(U[fixed], bc, atol=1e-9)
    assert 0.0 < np.abs(U[:, 0] - V[:, 0]).max() <= 0.1 + 1e-6


@pytest.mark.parametrize("solver", ["ours", "igl"])
def test_z_up_lattice_is_the_y_up_one_in_stage_axes(solver):
    """No stage is rotated: a Z-up lattice counts y from its +y end (grid frame
    (x, up, x × up)), so the same box authored Y-up and Z-up gets the same vertices, the
    same Kuhn tets and the same ARAP deformation, mapped by (x, y, z)_Y = (x, z, -y)_Z."""
    from usdlattice.solve.arap import precompute_lattice

    def to_y(P):  # Z-up stage axes -> the Y-up authoring of the same points
        P = np.asarray(P, dtype=float)
        return np.stack([P[..., 0], P[..., 2], -P[..., 1]], axis=-1)

    lo_y, hi_y = np.array([-0.33, 0.0, -0.21]), np.array([0.41, 1.17, 0.52])
    lat_y = build(lo_y, hi_y, 0.1, 1, 0.0, pad=0.05)
    lo_z = np.array([lo_y[0], -hi_y[2], lo_y[1]])
    hi_z = np.array([hi_y[0], -lo_y[2], hi_y[1]])
    lat_z = build(lo_z, hi_z, 0.1, 2, 0.0, pad=0.05)
    assert lat_y.mirror == -1 and lat_z.mirror == 1
    Vy, Vz = lat_y.vertices(), to_y(lat_z.vertices())
    key = {tuple(np.round(p, 9)): i for i, p in enumerate(Vy)}
    corr = np.array([key[tuple(np.round(p, 9))] for p in Vz])       # Z vertex -> Y vertex
    assert sorted(corr) == list(range(len(Vy)))
    tets = lambda T: {tuple(sorted(t)) for t in T.tolist()}          # noqa: E731
    assert tets(corr[lat_z.tets()]) == tets(lat_y.tets())
    # the same pull on both: same deformation, in each stage's axes
    mid = int(np.argmin(np.linalg.norm(Vy - 0.5 * (lo_y + hi_y), axis=1)))
    fixed_y = np.r_[lat_y.bottom(), mid]
    bc_y = Vy[fixed_y].copy()
    bc_y[-1] += (0.12, 0.05, -0.08)
    inv = np.argsort(corr)                                           # Y vertex -> Z vertex
    fixed_z = inv[fixed_y]
    from_y = lambda P: np.stack([P[..., 0], -P[..., 2], P[..., 1]], axis=-1)  # noqa: E731
    U_y = precompute_lattice(lat_y, fixed_y, solver=solver).solve(bc_y)
    U_z = precompute_lattice(lat_z, fixed_z, solver=solver).solve(from_y(bc_y))
    assert float(np.abs(U_y - Vy).max()) > 0.05
    assert float(np.abs(to_y(U_z)[inv] - U_y).max()) < 1e-6
