"""Contact sheet, movie and penetration plot on a synthetic QAData (no USD).

Image regression
----------------
The sheet and the plot are compared with cached PNGs in ``tests/images/``. A
missing cached image fails; to (re)write them, run::

    USDLATTICE_UPDATE_IMAGES=1 .venv/bin/python -m pytest -q tests/test_render.py

and look at the new PNGs before committing them.

Tolerance: the images must be the same size, the mean absolute difference over
all pixels and RGB channels must be at most ``MEAN_TOL`` = 0.5 (of 255), and at
most ``PIXEL_FRAC`` = 0.2 % of the pixels may differ by more than ``PIXEL_TOL`` =
48 in some channel. On one machine the output is bit-identical (a separate test
checks that two renders are equal); the slack is for anti-aliasing and font
hinting differences between Mesa/FreeType builds, which stay along edges. Measured
on the test sheet: one hand moved 3 cm in one panel gives (0.009, 0.004 %) and one
letter of the title (0.02, 0.009 %), which pass; a changed penetration caption
(0.27, 0.22 %), the body radius +5 mm (0.79, 0.19 %) and the result body moved
5 cm (1.3, 0.93 %) fail.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from usdlattice.solve.lattice import Lattice
from usdlattice.types import QAData

IMAGES = Path(__file__).parent / "images"
UPDATE = os.environ.get("USDLATTICE_UPDATE_IMAGES") == "1"
MEAN_TOL = 0.5
PIXEL_TOL = 48
PIXEL_FRAC = 0.002

# stick figure: 10 joints, Y-up
JOINTS = ["hips", "chest", "head", "l_hand", "r_hand", "l_knee", "l_foot", "r_knee",
          "r_foot", "head_end"]
PARENTS = np.array([-1, 0, 1, 1, 1, 0, 5, 0, 7, 2])
BONES = np.array([[0, 1], [1, 2], [1, 3], [1, 4], [0, 5], [5, 6], [0, 7], [7, 8]])
REST = np.array([[0.0, 1.0, 0.0], [0.0, 1.45, 0.0], [0.0, 1.7, 0.0], [0.0, 1.05, 0.25],
                 [0.0, 1.05, -0.25], [0.0, 0.5, 0.1], [0.0, 0.05, 0.1], [0.0, 0.5, -0.1],
                 [0.0, 0.05, -0.1], [0.0, 1.85, 0.0]])


def make_qa(n_frames: int = 20) -> QAData:
    """A stick figure walking 1.6 m along +X past a sphere at chest height.

    The "result" is the source pushed away from the sphere along -Z around the
    contact; the 4x5x3 lattice has a matching bump. Everything is deterministic.
    """
    from usdlattice.qa.layout import bone_penetration

    F = n_frames
    s = np.linspace(0.0, 1.0, F)
    src = np.repeat(REST[None], F, axis=0)
    src[:, :, 0] += 1.6 * s[:, None]
    swing = 0.18 * np.sin(2 * np.pi * 2 * s)
    src[:, [5, 6], 0] += swing[:, None] * np.array([0.5, 1.0])
    src[:, [7, 8], 0] -= swing[:, None] * np.array([0.5, 1.0])
    src[:, 3, 0] -= 0.7 * swing
    src[:, 4, 0] += 0.7 * swing
    center = np.array([0.95, 1.3, 0.32])
    centers = np.repeat(center[None, None], F, axis=0)
    radii = np.full((F, 1), 0.2)
    radii[-2:, 0] = 0.0                      # invisible at the last two frames
    w = np.exp(-((src[:, 0, 0] - center[0]) / 0.3) ** 2)
    res = src.copy()
    res[:, :, 2] -= 0.22 * w[:, None] * np.exp(-((src[:, :, 1] - center[1]) / 0.6) ** 2)
    r = 0.08
    pen_b = bone_penetration(src, BONES, r, centers, radii).max(axis=1)
    pen_a = bone_penetration(res, BONES, r, centers, radii).max(axis=1)
    lat = Lattice(origin=np.array([-0.3, 0.0, -0.5]), h=0.7, shape=(4, 5, 3), up=1)
    V = lat.vertices()
    d = np.linalg.norm((V - center) / np.array([0.5, 0.6, 0.8]), axis=1)
    U = V.copy()
    U[:, 2] -= 0.2 * np.exp(-d ** 2)
    moved = np.argsort(-np.linalg.norm(U - V, axis=1))[:3]
    return QAData(times=np.arange(1001, 1001 + F, dtype=float), tcps=24.0, up=1,
                  parents=PARENTS, bones=BONES, body_radius=r, source=src, result=res,
                  centers=centers, radii=radii, pen_before=pen_b, pen_after=pen_a,
                  ground=0.0, lattice_shape=lat.shape, lattice_rest=V, lattice_deformed=U,
                  constraint_rest=V[moved], constraint_target=U[moved],
                  pinned=V[lat.bottom()], title="synthetic walk past a sphere")


def read_png(path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))[..., :3]


def image_difference(a: np.ndarray, b: np.ndarray):
    """Mean absolute difference (0..255) and the fraction of pixels off by > PIXEL_TOL."""
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return float(d.mean()), float((d.max(axis=-1) > PIXEL_TOL).mean())


def check_image(path: Path, name: str):
    cached = IMAGES / name
    if UPDATE:
        IMAGES.mkdir(exist_ok=True)
        cached.write_bytes(path.read_bytes())
        return
    assert cached.exists(), (
        f"cached image {cached} is missing; regenerate with "
        f"USDLATTICE_UPDATE_IMAGES=1 .venv/bin/python -m pytest -q tests/test_render.py "
        f"and check it by eye")
    new, old = read_png(path), read_png(cached)
    assert new.shape == old.shape, f"{name}: size {new.shape} != cached {old.shape}"
    mean, frac = image_difference(new, old)
    assert mean <= MEAN_TOL and frac <= PIXEL_FRAC, (
        f"{name} differs from the cached image: mean |diff| {mean:.3f} (tol {MEAN_TOL}), "
        f"{100 * frac:.3f} % pixels off by > {PIXEL_TOL} (tol {100 * PIXEL_FRAC:.2f} %); "
        f"new image at {path}; if the change is intended, regenerate with "
        f"USDLATTICE_UPDATE_IMAGES=1")


def assert_not_blank(img: np.ndarray, min_std=20.0, min_colors=200):
    assert img.std() > min_std, f"image looks blank (std {img.std():.1f})"
    n = len(np.unique(img.reshape(-1, 3), axis=0))
    assert n > min_colors, f"image has only {n} distinct colours"


@pytest.fixture
def headless(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


@pytest.fixture(scope="module")
def qa():
    return make_qa()


def test_geometry_depths():
    from usdlattice.qa.layout import bone_penetration, segment_distance

    assert segment_distance([0, 1, 0], [-1, 0, 0], [1, 0, 0]) == pytest.approx(1.0)
    assert segment_distance([3, 0, 0], [-1, 0, 0], [1, 0, 0]) == pytest.approx(2.0)
    assert segment_distance([0, 1, 0], [0, 0, 0], [0, 0, 0]) == pytest.approx(1.0)
    pts = np.array([[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    d = bone_penetration(pts, np.array([[0, 1]]), 0.1, np.array([[[0.25, 0.5, 0.0]]]),
                         np.array([[0.2]]))
    assert d.shape == (1, 1) and d[0, 0] == pytest.approx(0.05)
    d0 = bone_penetration(pts, np.array([[0, 1]]), 0.1, np.array([[[0.25, 0.5, 0.0]]]),
                          np.array([[0.0]]))
    assert d0[0, 0] == 0.0


def test_key_frames(qa):
    from usdlattice.qa.layout import key_frames

    picks = key_frames(qa)
    frames = [f for f, _ in picks]
    assert 3 <= len(picks) <= 4
    assert int(np.argmax(qa.pen_before)) in frames
    assert frames == sorted(frames)
    assert any("idle" in lab for _, lab in picks)
    # a sphere the body is in on every frame: no frame is called idle
    from dataclasses import replace
    big = replace(qa, radii=np.full_like(qa.radii, 5.0))
    labels = [lab for _, lab in key_frames(big)]
    assert not any("idle" in lab for lab in labels), labels
    assert any(lab.startswith("least contact") for lab in labels), labels


def test_key_frames_name_the_contact_and_the_result_worst(qa):
    """With two contacts, the sheet says the one shown is the deepest; one from the first
    frame says so; a best effort's deepest result frame is shown even where the source is
    shallow (both had gone unseen: probe19e, 50 spheres on a walk, 10.4 cm left at a frame
    no panel showed)."""
    from dataclasses import replace

    from usdlattice.qa.layout import contacts, key_frames

    F = len(qa.times)
    pen = np.zeros(F)
    pen[2:5] = [0.02, 0.03, 0.02]           # a shallow first contact
    pen[11:15] = [0.04, 0.09, 0.06, 0.02]   # the deepest, the second
    after = np.zeros(F)
    after[3] = 0.04                         # left in the shallow one
    two = replace(qa, pen_before=pen, pen_after=after)
    picks = dict(key_frames(two))
    assert contacts(two) == 2
    assert picks[11] == "deepest contact's start" and picks[14] == "deepest contact's end"
    assert picks[12] == "deepest penetration"
    assert picks[3] == "deepest left in the result"
    assert len(picks) <= 5
    # one contact, from the first frame: said so; none left: no result column
    first = np.zeros(F)
    first[0:4] = [0.05, 0.04, 0.02, 0.01]
    one = replace(qa, pen_before=first, pen_after=np.zeros(F))
    labels = dict(key_frames(one))
    assert labels[0].startswith("in contact from the first frame"), labels
    assert not any("result" in lab for lab in labels.values())
    assert contacts(one) == 1 and labels[3] == "contact end"


def test_many_spheres_name_only_the_nearest(qa):
    """Fifty spheres: a panel names at most LABELS_MAX obstacles, the nearest the body at
    that frame (their names had covered the panels)."""
    from dataclasses import replace

    from usdlattice.qa.layout import labelled_obstacles
    from usdlattice.qa.style import LABELS_MAX
    from usdlattice.solve.body import sphere_gaps

    F = len(qa.times)
    rng = np.random.default_rng(3)
    C = np.repeat(rng.uniform([-1, 0.2, -2], [3, 2, 2], (1, 50, 3)), F, axis=0)
    R = np.full((F, 50), 0.1)
    many = replace(qa, centers=C, radii=R, groups=None)
    f = F // 2
    named = labelled_obstacles(many, f)
    assert len(named) == LABELS_MAX
    gap = np.minimum(*[sphere_gaps(P[f:f + 1], qa.bones, C[f:f + 1], R[f:f + 1],
                                   qa.body_radius)[0].min(axis=0)
                       for P in (qa.source, qa.result)])
    assert sorted(named) == sorted(np.argsort(gap)[:LABELS_MAX].tolist())
    # a few spheres: every one is named
    assert labelled_obstacles(qa, f) == [0]


def test_top_view_shows_a_detour(qa, tmp_path, headless):
    """A result that moves the pelvis aside (a path detour) gets a view from above: the
    views across the travel look along that move and cannot show it. The drawn paths are
    the pelvis' own, in the ground plane, across the travel; a result that keeps the
    pelvis within a body radius has no such view."""
    from dataclasses import replace

    from matplotlib.figure import Figure

    from usdlattice.qa.layout import path_move, shows_top_view, view_basis
    from usdlattice.qa.plot import draw_top_view
    from usdlattice.qa.render import contact_sheet

    F = len(qa.times)
    aside = 0.4 * np.sin(np.linspace(0.0, np.pi, F)) ** 2      # (F,) m, across the travel
    res = qa.source.copy()
    res[:, :, 2] -= aside[:, None]
    detour = replace(qa, result=res)
    hips, move = path_move(detour)
    assert hips == 0
    np.testing.assert_allclose(move, aside, atol=1e-12)
    assert shows_top_view(detour)
    still = qa.source.copy()
    still[:, :, 2] -= 0.9 * qa.body_radius          # moved, but within a body radius
    assert not shows_top_view(replace(qa, result=still))
    fig = Figure(figsize=(4, 3))
    ax = fig.add_axes([0.1, 0.1, 0.8, 0.8])
    assert draw_top_view(ax, detour, view_basis(detour), marks=[0, F // 2]) == \
        pytest.approx(aside.max(), abs=1e-12)
    lines = {ln.get_label().split()[0]: np.asarray(ln.get_xydata()) for ln in ax.lines
             if ln.get_label().startswith(("source", "result"))}
    # along the travel (+X) and across it: the result's path is the source's moved by the
    # detour, all of it on one side
    np.testing.assert_allclose(lines["source"][:, 0], qa.source[:, 0, 0], atol=1e-12)
    gap = lines["result"][:, 1] - lines["source"][:, 1]
    np.testing.assert_allclose(np.abs(gap), aside, atol=1e-12)
    assert np.all(np.sign(gap[aside > 1e-9]) == np.sign(gap[F // 2]))
    lo, hi = ax.get_ylim()
    assert lo <= min(lines["result"][:, 1].min(), lines["source"][:, 1].min()) and \
        hi >= max(lines["result"][:, 1].max(), lines["source"][:, 1].max())
    out = tmp_path / "detour.png"
    contact_sheet(detour, out)
    assert_not_blank(read_png(out))


def test_view_faces_travel(qa):
    from usdlattice.qa.layout import view_basis

    right, up, fwd = view_basis(qa)
    assert right @ np.array([1.0, 0, 0]) > 0.99     # travel +X goes to screen right
    assert up[1] > 0.9                              # Y up stays up
    assert abs(fwd[2]) > 0.9                        # looking along Z, across the walk


def test_contact_sheet(qa, tmp_path, headless):
    from usdlattice.qa.render import contact_sheet

    out = tmp_path / "sheet.png"
    shown = contact_sheet(qa, out)
    assert out.exists()
    img = read_png(out)
    assert img.shape[1] >= 1600 and img.shape[0] >= 900
    assert_not_blank(img)
    assert float(qa.times[int(np.argmax(qa.pen_before))]) in shown
    assert all(t in list(qa.times) for t in shown)
    check_image(out, "contact_sheet.png")


def test_contact_sheet_deterministic_and_frames(qa, tmp_path, headless):
    from usdlattice.qa.render import contact_sheet

    a, b = tmp_path / "a.png", tmp_path / "b.png"
    times = [1001.0, 1010.2, 1019.0]
    assert contact_sheet(qa, a, frames=times) == [1001.0, 1010.0, 1019.0]
    contact_sheet(qa, b, frames=times)
    assert np.array_equal(read_png(a), read_png(b))


def test_contact_sheet_z_up_no_lattice(tmp_path, headless):
    """Z-up stage, no lattice, no penetration: still a readable sheet."""
    from usdlattice.qa.layout import view_basis
    from usdlattice.qa.render import contact_sheet

    q = make_qa(12)
    swap = np.array([0, 2, 1])
    for name in ("source", "result", "centers", "lattice_rest", "lattice_deformed"):
        setattr(q, name, np.asarray(getattr(q, name))[..., swap] * np.array([1, -1, 1]))
    q.up = 2
    q.centers = q.centers + np.array([0.0, 0.0, 5.0])            # far above: no contact
    q.pen_before = np.zeros(12)
    q.pen_after = np.zeros(12)
    q.lattice_shape = (0, 0, 0)
    q.lattice_rest = q.lattice_deformed = np.zeros((0, 3))
    right, up, _ = view_basis(q)
    assert up[2] > 0.9 and right[0] > 0.99
    out = tmp_path / "z.png"
    shown = contact_sheet(q, out, size=(1600, 900))
    assert len(shown) >= 3
    img = read_png(out)
    assert img.shape[:2] == (900, 1600)
    assert_not_blank(img)


def test_penetration_plot(qa, tmp_path):
    from usdlattice.qa.plot import active_intervals, penetration_plot

    runs = active_intervals(qa)
    assert len(runs) == 1 and runs[0]
    f0, f1 = runs[0][0]
    assert f0 <= int(np.argmax(qa.pen_before)) <= f1
    assert f1 < len(qa.times) - 2                    # invisible at the last frames
    out = tmp_path / "pen.png"
    penetration_plot(qa, out)
    img = read_png(out)
    assert_not_blank(img, min_std=10.0, min_colors=50)
    out2 = tmp_path / "pen2.png"
    penetration_plot(qa, out2)
    assert out.read_bytes() == out2.read_bytes()
    check_image(out, "penetration_plot.png")


def test_penetration_plot_marks_plausibility_defects(qa, tmp_path):
    """Frames with a reversed hinge, a twisted limb or a pop (the report's
    metrics.plausibility.frames) are marked along the time axis, one row per kind, counted
    in the legend; without defects nothing is drawn."""
    from dataclasses import replace

    from matplotlib.figure import Figure

    from usdlattice.qa.plot import draw_penetration
    from usdlattice.qa.style import seconds

    t = seconds(qa)
    marked = replace(qa, defects={"hinge": [3, 4, 5], "twist": [], "pop": [7, 999]})
    fig = Figure()
    ax = fig.add_subplot()
    draw_penetration(ax, marked)
    rows = {c.get_label(): c.get_offsets() for c in ax.collections if c.get_label().startswith(("reversed", "twisted", "pop"))}
    assert set(rows) == {"reversed hinge (3)", "pop (1)"}          # out-of-range frame dropped
    np.testing.assert_allclose(rows["reversed hinge (3)"][:, 0], t[[3, 4, 5]])
    np.testing.assert_allclose(rows["pop (1)"][:, 0], t[[7]])
    labels = [x.get_text() for x in ax.get_legend().get_texts()]
    assert "reversed hinge (3)" in labels and "pop (1)" in labels
    fig2 = Figure()
    ax2 = fig2.add_subplot()
    draw_penetration(ax2, qa)
    assert not [c for c in ax2.collections if c.get_label().startswith(("reversed", "pop"))]
    out = tmp_path / "marked.png"
    from usdlattice.qa.plot import penetration_plot

    penetration_plot(marked, out)
    assert_not_blank(read_png(out), min_std=10.0, min_colors=50)


def test_movie_gif(qa, tmp_path, headless):
    import imageio.v3 as iio

    from usdlattice.qa.render import movie

    out = tmp_path / "m.gif"
    n = movie(qa, out, size=(480, 240))
    frames = iio.imread(out, index=None)
    assert n == len(qa.times) and frames.shape[0] == n
    assert frames.shape[1:3] == (240, 480)
    assert frames[n // 2].std() > 10


def test_movie_errors(qa, tmp_path):
    from usdlattice.errors import OutputError
    from usdlattice.qa.render import movie

    with pytest.raises(OutputError, match="gif or .mp4"):
        movie(qa, tmp_path / "m.avi")
    with pytest.raises(OutputError, match="does not exist"):
        movie(qa, tmp_path / "nowhere" / "m.gif")


def test_imports_stay_light():
    code = ("import sys, usdlattice.solve.lattice, usdlattice.types, usdlattice.qa.render, "
            "usdlattice.qa.plot; heavy = [m for m in ('vtkmodules', 'pyvista', 'matplotlib') "
            "if m in sys.modules]; assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_movie_mp4(qa, tmp_path, headless):
    pytest.importorskip("imageio_ffmpeg")
    from usdlattice.qa.render import movie

    out = tmp_path / "m.mp4"
    assert movie(qa, out, size=(320, 192)) == len(qa.times)
    assert out.stat().st_size > 1000


def test_movie_mp4_without_ffmpeg(qa, tmp_path, monkeypatch):
    from usdlattice.errors import OutputError
    from usdlattice.qa.render import movie

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)    # import fails
    with pytest.raises(OutputError, match="imageio-ffmpeg"):
        movie(qa, tmp_path / "m.mp4")


def make_skinned_qa(n_frames: int = 20) -> QAData:
    """:func:`make_qa` with a bound mesh: an open tube (radius 7 cm) along every bone,
    its rings weighted linearly from the bone's parent joint to its child joint, so that
    with translation-only joint transforms the tubes follow the stick figure."""
    from usdlattice.solve.skin import skin_points
    from usdlattice.types import Skin

    qa = make_qa(n_frames)
    around, rings, r = 12, 6, 0.07
    th = np.linspace(0, 2 * np.pi, around, endpoint=False)
    pts, jts, wts, tri = [], [], [], []
    for a, b in BONES:
        A, B = REST[a], REST[b]
        d = (B - A) / np.linalg.norm(B - A)
        u = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        t = np.linspace(0, 1, rings)
        base = sum(len(p) for p in pts)
        ring = (A + np.outer(t, B - A))[:, None] + r * (np.cos(th)[None, :, None] * u
                                                         + np.sin(th)[None, :, None] * v)
        pts.append(ring.reshape(-1, 3))
        tt = np.repeat(t, around)
        jts.append(np.stack([np.full(len(tt), a), np.full(len(tt), b)], axis=1))
        wts.append(np.stack([1 - tt, tt], axis=1))
        for i in range(rings - 1):
            for k in range(around):
                p0, p1 = base + i * around + k, base + i * around + (k + 1) % around
                tri += [[p0, p1, p1 + around], [p0, p1 + around, p0 + around]]
    J = len(JOINTS)
    bind = np.repeat(np.eye(4)[None], J, axis=0)
    bind[:, 3, :3] = REST
    skin = Skin(points=np.concatenate(pts), joints=np.concatenate(jts),
                weights=np.concatenate(wts), inv_bind=np.linalg.inv(bind), meshes=["/Body"],
                counts=np.array([sum(len(p) for p in pts)]), methods=["classicLinear"],
                faces=np.array(tri, dtype=np.int64))

    def world(pos):
        W = np.repeat(np.repeat(np.eye(4)[None, None], pos.shape[0], 0), J, 1)
        W[:, :, 3, :3] = pos
        return W

    qa.skin, qa.source_world, qa.result_world = skin, world(qa.source), world(qa.result)
    for name, W in (("pen_before", qa.source_world), ("pen_after", qa.result_world)):
        X = skin_points(skin, W)
        d = np.linalg.norm(X[:, :, None] - qa.centers[:, None], axis=-1)
        setattr(qa, name, np.maximum(0, np.where(qa.radii[:, None] > 0,
                                                 qa.radii[:, None] - d, 0).max(axis=(1, 2))))
    return qa


def test_vertex_depth():
    from usdlattice.qa.draw import vertex_depth

    X = np.array([[0.0, 0, 0], [0.15, 0, 0], [1.0, 0, 0]])
    c = np.array([[0.0, 0, 0], [0.2, 0, 0]])
    np.testing.assert_allclose(vertex_depth(X, c, np.array([0.1, 0.0])), [0.1, 0.0, 0.0])
    np.testing.assert_allclose(vertex_depth(X, c, np.array([0.1, 0.1])), [0.1, 0.05, 0.0])


def test_contact_sheet_skinned_mesh(tmp_path, headless):
    """With a skin the body panels show the skinned mesh coloured by each vertex's depth:
    the source's deepest frame has depth-coloured (orange to red) pixels, the capsule
    sheet of the same motion does not look the same."""
    from usdlattice.qa.render import contact_sheet

    qa = make_skinned_qa()
    assert qa.has_skin and qa.pen_before.max() > 0.02
    out = tmp_path / "skin.png"
    shown = contact_sheet(qa, out)
    assert float(qa.times[int(np.argmax(qa.pen_before))]) in shown
    img = read_png(out).astype(int)
    assert_not_blank(img)
    H = img.shape[0]
    top = img[: H // 2]          # the source row (and the title)
    hot = (top[..., 0] > 180) & (top[..., 1] < 150) & (top[..., 2] < 90)
    assert hot.sum() > 50, "no depth-coloured skin in the source row"
    plain = tmp_path / "capsules.png"
    contact_sheet(make_qa(), plain)
    assert image_difference(img, read_png(plain))[0] > 2 * MEAN_TOL
    check_image(out, "contact_sheet_skin.png")
