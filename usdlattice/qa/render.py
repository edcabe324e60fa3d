"""QA pictures of a deformation: a contact sheet (PNG) and a before/after movie.

PyVista (VTK) is imported only inside the functions that draw, so importing this
module is cheap and pulls in neither VTK nor matplotlib. Rendering is always
off-screen; with no ``DISPLAY`` VTK uses EGL (Debian: ``libegl1``,
``libegl-mesa0``, ``libgl1-mesa-dri``) or, failing that, OSMesa (``libosmesa6``).

Everything is drawn with fixed colours, sizes, lights and camera, so rendering the
same :class:`~usdlattice.types.QAData` twice on the same machine gives the same
pixels.

Colours
-------
* Body: the skinned mesh where the QA data has one (each vertex by its depth inside
  the spheres), capsules otherwise (each by the depth of its bone into the nearest
  sphere); grey for none (< 1 mm), then yellow -> dark red up to :data:`DEPTH_MAX`
  (10 cm; deeper is drawn as 10 cm).
* Obstacles: translucent blue spheres.
* Joints that are not capsule bones: thin dark grey lines to their parents.
* Lattice: rest layer thin grey, deformed layer from light to dark blue by vertex
  displacement, constraint segments red (dot at the target), pinned vertices black.

Performance: one 1800 x 1000 sheet takes about 1 s (2 s in a fresh process,
importing VTK and matplotlib); a movie about 0.1 s per frame.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from usdlattice.constants import PEN_FRAME_EPS
from usdlattice.errors import OutputError

from .draw import (BodyActors, LatticeSlice, add_ground, ground_plane, in_layer, lattice_actors,
                   load_pyvista, new_plotter, segment_lines)
from .layout import (Camera, contacts, deepest_contact, frames_from_times, key_frames,
                     labelled_obstacles, motion_box, shows_top_view)
from .style import (CONSTRAINT_COLOR, DEPTH_MAX, LINK_COLOR, PINNED_COLOR, REST_COLOR, depth_cmap,
                    displacement_cmap, scale_max, seconds)

#: Most frames a movie keeps (frames are subsampled evenly beyond this).
MOVIE_MAX_FRAMES = 120


_SHEET_MIN = (1600, 900)


# --------------------------------------------------------------------------- geometry


# --------------------------------------------------------------------------- key frames


# --------------------------------------------------------------------------- camera


# --------------------------------------------------------------------------- colours


# --------------------------------------------------------------------------- meshes


# --------------------------------------------------------------------------- lattice


# --------------------------------------------------------------------------- backend


def _check_qa(qa):
    F = len(qa.times)
    src = np.asarray(qa.source)
    res = np.asarray(qa.result)
    if F == 0:
        raise ValueError("QAData has no frames")
    if src.shape != res.shape or src.ndim != 3 or src.shape[0] != F:
        raise ValueError(f"source {src.shape} and result {res.shape} must both be (F={F},J,3)")
    if len(qa.pen_before) != F or len(qa.pen_after) != F:
        raise ValueError("pen_before / pen_after must have one value per frame")


def _bodies(qa):
    """``((source positions, source world), (result positions, result world))``; the
    world transforms only where the skinned mesh is drawn."""
    if qa.has_skin:
        return ((qa.source, qa.source_world), (qa.result, qa.result_world))
    return ((qa.source, None), (qa.result, None))


def _body_caption(qa):
    if qa.has_skin:
        return f"body: skinned mesh, {qa.skin.n_points} vertices"
    return f"body radius {_fmt_cm(qa.body_radius)}"


def _writable(path):
    path = Path(path)
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {path}: folder {path.parent} does not exist")
    return path


# --------------------------------------------------------------------------- sheet
#: A sphere's name on a panel, in pixels: its height, and its width per character (10 pt
#: DejaVu Sans Bold at 100 dpi).
_LABEL_H, _LABEL_W = 13.0, 9.0


def _fmt_cm(x):
    return f"{100.0 * float(x):.1f} cm"


def _fit(pt, text, width_px, em=0.56):
    """Font size (pt, at 100 dpi) at most ``pt`` for ``text`` to fit ``width_px``.

    ``em`` is the mean glyph width in ems (DejaVu Sans: about 0.56, bold 0.62).
    """
    return float(min(pt, 0.95 * width_px / (em * len(text) * 100.0 / 72.0)))


def _contacts(qa):
    """`` (N contacts)`` where the source has more than one (:func:`contacts`)."""
    n = contacts(qa)
    return f" ({n} contacts)" if n > 1 else ""


def _frame_caption(qa, f, sec):
    return f"frame {f}  ·  t = {float(qa.times[f]):g}  ·  {sec[f]:.2f} s"


def _label_spheres(ax, qa, f, cam, w, h):
    """Write ``S<i>`` beside every obstacle visible at frame ``f`` on an image Axes (with
    many, the ones nearest the body: :func:`labelled_obstacles`): once per obstacle, by its
    sphere farthest up and right on the image (a box's covering spheres are one obstacle,
    :meth:`QAData.obstacle_groups`); a name that would overlap one already written goes a
    line or two below or above it, else is left out."""
    S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
    groups = qa.obstacle_groups()
    named = labelled_obstacles(qa, f) if S else []
    corner = cam.right + cam.up
    best = {}
    for s in range(S):
        r = float(qa.radii[f, s])
        if r <= 0:
            continue
        c = np.asarray(qa.centers[f, s], float)
        p = c + 0.72 * r * corner
        key = float(p @ corner)
        g = int(groups[s])
        if g not in best or key > best[g][0]:
            best[g] = (key, p)
    placed = []     # (x0, y0, x1, y1) of the names written, pixels
    for g in named:
        if g not in best:
            continue
        x, y0 = cam.project(best[g][1], w, h)[0]
        text = f"S{g}"
        if not (0 <= x < w - 20 and 12 <= y0 < h):
            continue
        for k in (0, 1, -1, 2, -2):     # where another name is, one line below or above
            y = y0 + k * _LABEL_H
            box = (x + 2, y - 2 - _LABEL_H, x + 2 + _LABEL_W * len(text), y - 2)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3]
                       for b in placed):
                break
        else:
            continue
        placed.append(box)
        ax.text(x + 2, y - 2, text, ha="left", va="bottom", fontsize=10,
                weight="bold", color="#1d4e89")


def contact_sheet(qa, path, frames=None, size=(1800, 1000)) -> list:
    """Write one PNG sheet comparing the source and the deformed motion.

    Layout: a title band (``qa.title``, clip length, body radius, deepest
    penetration before/after); two rows of 3D panels, *source* above *result*, one
    numbered column per key frame (see :func:`key_frames`) headed by its label,
    frame index, time code and seconds, each panel captioned with the penetration
    at that frame in cm (red above :data:`~usdlattice.constants.PEN_FRAME_EPS`);
    under them, the penetration depth over time with the key frames' numbers, and
    the lattice panel (one layer of the lattice, rest vs deformed, constraint
    segments, pinned vertices of that layer, skeleton and obstacles at the deepest
    frame; see :class:`LatticeSlice`). Colour bars on the right. Spheres are
    labelled ``S<i>`` as in the plot's legend.

    The body panels share one parallel camera (see :func:`view_basis`) framing the
    bodies over the whole motion. The lattice panel looks the same way, or from
    above when the lattice moves mostly across that view.

    Parameters
    ----------
    qa : QAData
    path : str or Path
        Output ``.png``.
    frames : sequence of float, optional
        Time codes to show (nearest frames); default: key frames.
    size : (2,) int
        Width and height in pixels, at least 1600 x 900.

    Returns
    -------
    times : list of float
        Time codes of the frames shown, in column order.
    """
    _check_qa(qa)
    W, H = int(size[0]), int(size[1])
    if W < _SHEET_MIN[0] or H < _SHEET_MIN[1]:
        raise ValueError(f"sheet size must be at least {_SHEET_MIN[0]}x{_SHEET_MIN[1]}, "
                         f"got {W}x{H}")
    path = _writable(path)
    picks = key_frames(qa) if frames is None else frames_from_times(qa, frames)
    n = len(picks)
    sec = seconds(qa)

    # ---- layout in pixels (x from the left, y from the top)
    pad, title_h, label_w, cb_w, header_h, gap, gap3 = 14, 66, 34, 104, 44, 8, 58
    grid_w = W - 2 * pad - label_w - cb_w
    ph = int((H - title_h - header_h - gap - gap3 - pad) / 2.8)
    r3h = H - title_h - header_h - gap - gap3 - pad - 2 * ph
    pw = int((grid_w - gap * (n - 1)) / n)
    x0 = pad + label_w
    y_rows = [title_h + header_h, title_h + header_h + ph + gap]
    y3 = y_rows[1] + ph + gap3

    lo, hi = motion_box(qa)
    cam = Camera(qa, lo, hi)
    deep_f = int(np.argmax(qa.pen_before))
    has_lattice = np.asarray(qa.lattice_rest).size > 0 and np.prod(qa.lattice_shape) > 0
    sl = (LatticeSlice(qa, (cam.right, cam.up, cam.fwd), deepest_contact(qa))
          if has_lattice else None)
    disp_max = scale_max(sl.max_disp if sl is not None else 0.0)
    lat_cam = cam
    if sl is not None:      # framing the lattice and the motion
        lat_cam = Camera(qa, np.minimum(lo, sl.box[0]), np.maximum(hi, sl.box[1]), sl.basis)
    # the lattice panel takes the width its picture needs (38..62 %), the plot the rest;
    # where the pelvis moves aside (a path detour), a view from above between them
    top = shows_top_view(qa)
    top_w = int(np.clip(1.3 * r3h, 0.2 * grid_w, 0.3 * grid_w)) if top else 0
    lat_w = int(np.clip(r3h * lat_cam.half_w / lat_cam.half_h, 0.38 * grid_w,
                        (0.45 if top else 0.62) * grid_w))
    plot_w = grid_w - lat_w - top_w - (4 if top else 2) * gap
    top_x = x0 + plot_w + 2 * gap
    lat_x = top_x + (top_w + 2 * gap if top else 0)

    # ---- 3D panels
    pv = load_pyvista()
    ground = ground_plane(pv, qa, lo, hi, cam)
    images = {}

    p = new_plotter(pv, (pw, ph))
    try:
        body = BodyActors(pv, qa)
        body_acts = body.add_to(p) + add_ground(p, ground)
        p.enable_anti_aliasing("msaa", multi_samples=8)
        for col, (f, _) in enumerate(picks):
            for row, (pos, wld) in enumerate(_bodies(qa)):
                body.set_frame(np.asarray(pos[f], float), f, None if wld is None else wld[f])
                cam.apply(p, pw / ph)
                p.render()
                images[row, col] = p.screenshot(return_img=True)
        if sl is not None:
            for a in body_acts:
                p.remove_actor(a, render=False)
            p.window_size = [lat_w, r3h]
            obst = BodyActors(pv, qa, with_body=False)
            obst.set_frame(np.asarray(qa.source[deep_f], float), deep_f)
            obst.add_to(p)
            lattice_actors(pv, p, qa, sl, disp_max)
            par = np.asarray(qa.parents, dtype=np.int64)
            kids = np.flatnonzero(par >= 0)
            if len(kids):
                pos = np.asarray(qa.source[deep_f], float)
                p.add_mesh(segment_lines(pv, pos[par[kids]], pos[kids]), color=LINK_COLOR,
                           line_width=2, lighting=False, reset_camera=False)
            lat_cam.apply(p, lat_w / r3h)
            p.render()
            images["lattice"] = p.screenshot(return_img=True)
    finally:
        p.close()

    # ---- composition (matplotlib, Agg, fixed style)
    import matplotlib
    import matplotlib.style
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from .plot import draw_penetration, draw_top_view

    def box(x, y, w, h):
        return [x / W, 1.0 - (y + h) / H, w / W, h / H]

    with matplotlib.style.context("default"), matplotlib.rc_context({"font.family": "DejaVu Sans"}):
        fig = Figure(figsize=(W / 100.0, H / 100.0), dpi=100, facecolor="white")
        title = qa.title or "usdlattice QA"
        fig.text(pad / W, 1 - 12 / H, title, ha="left", va="top",
                 fontsize=_fit(19, title, W - 2 * pad, 0.62), weight="bold")
        S = qa.radii.shape[1] if np.ndim(qa.radii) == 2 else 0
        n_ob = len(np.unique(qa.obstacle_groups())) if S else 0
        obs = f"{S} sphere{'s' if S != 1 else ''}" if n_ob == S else \
            f"{n_ob} obstacle{'s' if n_ob != 1 else ''} ({S} spheres)"
        sub = (f"{len(qa.times)} frames, t = {float(qa.times[0]):g} to {float(qa.times[-1]):g} "
               f"at {float(qa.tcps):g} time codes/s  ·  {_body_caption(qa)}  ·  "
               f"{obs}  ·  deepest penetration "
               f"{_fmt_cm(np.max(qa.pen_before))} in the source{_contacts(qa)}, "
               f"{_fmt_cm(np.max(qa.pen_after))} in the result")
        fig.text(pad / W, 1 - 44 / H, sub, ha="left", va="top",
                 fontsize=_fit(12, sub, W - 2 * pad), color="#333333")
        for row, name in enumerate(("source", "result")):
            fig.text((pad + label_w / 2) / W, 1 - (y_rows[row] + ph / 2) / H, name,
                     rotation=90, ha="center", va="center", fontsize=16, weight="bold")
        for col, (f, lab) in enumerate(picks):
            x = x0 + col * (pw + gap)
            head = f"{col + 1}   {lab}" if lab else f"{col + 1}"
            fig.text((x + pw / 2) / W, 1 - (title_h + 8) / H, head, ha="center", va="top",
                     fontsize=_fit(13, head, pw, 0.62), weight="bold")
            cap = _frame_caption(qa, f, sec)
            fig.text((x + pw / 2) / W, 1 - (title_h + 27) / H, cap, ha="center", va="top",
                     fontsize=_fit(11.5, cap, pw), color="#333333")
            for row, pen in enumerate((qa.pen_before, qa.pen_after)):
                ax = fig.add_axes(box(x, y_rows[row], pw, ph))
                ax.imshow(images[row, col], interpolation="none", aspect="auto")
                ax.set_xticks([])
                ax.set_yticks([])
                for s in ax.spines.values():
                    s.set_color("#b0b0b0")
                _label_spheres(ax, qa, f, cam, pw, ph)
                bad = pen[f] > PEN_FRAME_EPS
                txt = f"penetration {_fmt_cm(pen[f])}"
                ax.text(0.03, 0.96, txt, transform=ax.transAxes,
                        ha="left", va="top", fontsize=_fit(12.5, txt, 0.9 * pw, 0.64),
                        weight="bold",
                        color="#c92a2a" if bad else "#2b8a3e",
                        bbox=dict(facecolor="white", edgecolor="none", alpha=0.85, pad=2.5))
        # penetration over time (legend above the axes, key frames numbered as the columns)
        head3 = y3 - gap3 + 4
        ax = fig.add_axes(box(x0 + 58, y3, plot_w - 58, r3h - 34))
        draw_penetration(ax, qa, marks=[f for f, _ in picks], legend_fontsize=10, compact=True)
        fig.text((x0 + plot_w / 2) / W, 1 - head3 / H, "penetration depth over time",
                 ha="center", va="top", fontsize=13, weight="bold")
        if top:     # from above: the pelvis' path, source and result, and the obstacles
            axt = fig.add_axes(box(top_x + 52, y3, top_w - 52, r3h - 34))
            draw_top_view(axt, qa, (cam.right, cam.up, cam.fwd),
                                  marks=[f for f, _ in picks], fontsize=10)
            head = "from above: the pelvis' path"
            fig.text((top_x + top_w / 2) / W, 1 - head3 / H, head, ha="center", va="top",
                     fontsize=_fit(13, head, top_w, 0.62), weight="bold")
        # lattice
        axl = fig.add_axes(box(lat_x, y3, lat_w, r3h))
        axl.set_xticks([])
        axl.set_yticks([])
        for s in axl.spines.values():
            s.set_color("#b0b0b0")
        if sl is not None:
            from matplotlib.lines import Line2D

            axl.imshow(images["lattice"], interpolation="none", aspect="auto")
            _label_spheres(axl, qa, deep_f, lat_cam, lat_w, r3h)
            axname = "XYZ"[sl.axis]
            lat_title = (f"lattice {sl.shape[0]}×{sl.shape[1]}×{sl.shape[2]}, {sl.view} view "
                         f"of layer {sl.index + 1}/{sl.shape[sl.axis]} "
                         f"({axname} = {sl.coord:.2f} m)")
            n_pin = int(in_layer(sl, np.asarray(qa.pinned, float).reshape(-1, 3)).sum())
            key = [Line2D([], [], color=REST_COLOR, lw=1.5, label="rest"),
                   Line2D([], [], color=displacement_cmap()(0.8), lw=2.5,
                          label=f"deformed (max {_fmt_cm(sl.max_disp)})"),
                   Line2D([], [], color=CONSTRAINT_COLOR, lw=2.5, label="constraint"),
                   Line2D([], [], color=PINNED_COLOR, marker="o", ms=4, lw=0,
                          label=f"pinned ({n_pin} in layer)")]
            axl.legend(handles=key, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=4,
                       frameon=False, fontsize=10, handlelength=1.5, columnspacing=1.0,
                       borderaxespad=0.1, handletextpad=0.4)
            axl.text(0.01, 0.02, f"skeleton, obstacles: frame {deep_f}",
                     transform=axl.transAxes, ha="left", va="bottom", fontsize=9.5,
                     color="#444444")
        else:
            lat_title = "lattice"
            axl.text(0.5, 0.5, "no lattice in this QA data", transform=axl.transAxes,
                     ha="center", va="center", fontsize=13, color="#666666")
        fig.text((lat_x + lat_w / 2) / W, 1 - head3 / H, lat_title, ha="center", va="top",
                 fontsize=13, weight="bold")
        # colour bars
        cbx = W - pad - cb_w + 22
        cax = fig.add_axes(box(cbx, y_rows[0] + 10, 20, 2 * ph + gap - 20))
        cb = fig.colorbar(ScalarMappable(Normalize(0, DEPTH_MAX * 100), depth_cmap()), cax=cax)
        cb.set_label("body penetration depth (cm)", fontsize=12)
        cb.ax.tick_params(labelsize=10.5)
        cb.set_ticks(np.arange(0, DEPTH_MAX * 100 + 1e-9, 1))
        cb.set_ticklabels([f"{v:g}" for v in np.arange(0, DEPTH_MAX * 100 + 1e-9, 1)][:-1]
                          + [f"≥{DEPTH_MAX * 100:g}"])
        cax2 = fig.add_axes(box(cbx, y3 + 6, 20, r3h - 12))
        cb2 = fig.colorbar(ScalarMappable(Normalize(0, disp_max * 100), displacement_cmap()),
                           cax=cax2)
        cb2.set_label("lattice displacement (cm)", fontsize=12)
        cb2.ax.tick_params(labelsize=10.5)
        try:
            fig.savefig(path, dpi=100, metadata={"Software": None})
        except OSError as e:
            raise OutputError(f"cannot write {path}: {e}") from e
    return [float(qa.times[f]) for f, _ in picks]


# --------------------------------------------------------------------------- movie
def _fonts(size):
    """DejaVu Sans regular and bold at ``size`` px, from matplotlib's own font files."""
    import matplotlib
    from PIL import ImageFont

    d = Path(matplotlib.get_data_path()) / "fonts" / "ttf"
    return {"regular": ImageFont.truetype(str(d / "DejaVuSans.ttf"), size),
            "bold": ImageFont.truetype(str(d / "DejaVuSans-Bold.ttf"), size)}


def movie(qa, path, fps=None, size=None) -> int:
    """Write a before/after animation, source left and result right.

    Frames are subsampled evenly to at most :data:`MOVIE_MAX_FRAMES`. ``.gif`` is
    always available (Pillow); ``.mp4`` needs the ``imageio-ffmpeg`` package.

    Parameters
    ----------
    qa : QAData
    path : str or Path
        ``.gif`` or ``.mp4``.
    fps : float, optional
        Frames per second; default real time for the kept frames, at least 8 and at
        most 30.
    size : (2,) int, optional
        Width and height in pixels; default 1280 x 720 (mp4) or 960 x 540 (gif).

    Returns
    -------
    n : int
        Number of frames written.
    """
    _check_qa(qa)
    path = _writable(path)
    ext = path.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise OutputError(f"cannot write a movie as {path.name}: use .gif or .mp4")
    if ext == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as e:
            raise OutputError("writing .mp4 needs the imageio-ffmpeg package "
                              "(pip install imageio-ffmpeg); .gif works without it") from e
    F = len(qa.times)
    step = max(1, math.ceil(F / MOVIE_MAX_FRAMES))
    idx = list(range(0, F, step))
    if fps is None:
        tcps = float(qa.tcps) if qa.tcps and qa.tcps > 0 else 24.0
        fps = min(30.0, max(8.0, tcps / step))
    if size is None:
        size = (1280, 720) if ext == ".mp4" else (960, 540)
    W, H = int(size[0]) // 16 * 16, int(size[1]) // 16 * 16
    sec = seconds(qa)

    head = max(28, H // 14)
    gap = max(4, W // 200)
    pw, ph = (W - gap) // 2, H - head
    pv = load_pyvista()
    lo, hi = motion_box(qa)
    cam = Camera(qa, lo, hi)
    ground = ground_plane(pv, qa, lo, hi, cam)
    p = new_plotter(pv, (pw, ph))
    panels = []
    try:
        body = BodyActors(pv, qa)
        body.add_to(p)
        add_ground(p, ground)
        p.enable_anti_aliasing("msaa", multi_samples=4)
        for f in idx:
            pair = []
            for pos, wld in _bodies(qa):
                body.set_frame(np.asarray(pos[f], float), f, None if wld is None else wld[f])
                cam.apply(p, pw / ph)
                p.render()
                pair.append(p.screenshot(return_img=True))
            panels.append(pair)
    finally:
        p.close()

    from PIL import Image, ImageDraw

    fonts = _fonts(max(12, H // 34))
    frames = []
    for f, (a, b) in zip(idx, panels):
        im = Image.new("RGB", (W, H), "white")
        im.paste(Image.fromarray(a[..., :3]), (0, head))
        im.paste(Image.fromarray(b[..., :3]), (pw + gap, head))
        d = ImageDraw.Draw(im)
        d.text((gap, head // 2), qa.title or "usdlattice QA", font=fonts["bold"], fill="black",
               anchor="lm")
        d.text((W - gap, head // 2), _frame_caption(qa, f, sec), font=fonts["regular"],
               fill="#333333", anchor="rm")
        for col, (name, pen) in enumerate((("source", qa.pen_before), ("result", qa.pen_after))):
            x = col * (pw + gap) + gap * 2
            d.text((x, head + gap * 2), name, font=fonts["bold"], fill="black")
            bad = pen[f] > PEN_FRAME_EPS
            d.text((x, head + ph - gap * 2), f"penetration {_fmt_cm(pen[f])}",
                   font=fonts["bold"], fill="#c92a2a" if bad else "#2b8a3e", anchor="ld")
        frames.append(np.asarray(im))

    import imageio.v2 as imageio
    try:
        if ext == ".gif":
            imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
        else:
            with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", quality=7,
                                    macro_block_size=16) as w:
                for fr in frames:
                    w.append_data(fr)
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e}") from e
    return len(frames)
