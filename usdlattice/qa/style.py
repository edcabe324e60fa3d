"""The QA pictures' fixed look: colours, colour scales, sizes, the camera's elevation.

Shared by the contact sheet, the movie and the penetration plot, so they agree.
matplotlib is imported only inside the colour-scale functions.
"""
from __future__ import annotations

import math

import numpy as np

#: Upper end of the body colour scale (m); deeper penetration gets the last colour.
DEPTH_MAX = 0.10


#: Depth below which a bone is drawn in the neutral "no contact" colour (m).
DEPTH_NONE = 0.001


#: Camera elevation above the horizontal (degrees).
ELEVATION_DEG = 12.0


#: Most obstacles a panel names (``S<i>``); with more, the ones nearest the body.
LABELS_MAX = 4

#: The contact sheet adds a view from above where the result moves the pelvis in the
#: ground plane by more than this many body radii (layout.shows_top_view).
TOP_VIEW_MIN_RADII = 1.0


BACKGROUND = "#ffffff"


BODY_NEUTRAL = (0.74, 0.77, 0.80)


SPHERE_COLOR = "#3a7bd5"


SPHERE_OPACITY = 0.28


LINK_COLOR = "#4d4d4d"


GROUND_COLOR = "#f0ede6"


GROUND_LINE_COLOR = "#c9c1b1"


REST_COLOR = "#9a9a9a"


CONSTRAINT_COLOR = "#d62728"


PINNED_COLOR = "#111111"


SOURCE_COLOR = "#d9480f"   # penetration curve "before" (plot)


RESULT_COLOR = "#1c7ed6"   # penetration curve "after" (plot)


def seconds(qa) -> np.ndarray:
    """Stage time of every frame in seconds (``times / tcps``), ``(F,) float``."""
    tcps = float(qa.tcps) if qa.tcps and qa.tcps > 0 else 24.0
    return np.asarray(qa.times, dtype=float) / tcps


def depth_cmap():
    """Body colour map (matplotlib), to be used with ``Normalize(0, DEPTH_MAX * 100)`` cm."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    n = 256
    base = colormaps["YlOrRd"](np.linspace(0.18, 1.0, n))
    k = max(1, int(round(n * DEPTH_NONE / DEPTH_MAX)))
    base[:k, :3] = BODY_NEUTRAL
    return ListedColormap(base, name="usdlattice_depth")


def displacement_cmap():
    """Lattice displacement colour map (matplotlib)."""
    from matplotlib import colormaps
    from matplotlib.colors import ListedColormap

    return ListedColormap(colormaps["Blues"](np.linspace(0.3, 1.0, 256)),
                          name="usdlattice_displacement")


def nice_ceil(x):
    """Smallest of 1, 2, 5 x 10^k not below ``x`` (x > 0)."""
    e = math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * 10 ** e >= x - 1e-12:
            return m * 10 ** e
    return 10 ** (e + 1)


def scale_max(x):
    """Top of a colour scale for values up to ``x`` meters: a multiple of a 1-2-5 step."""
    x = max(float(x), 0.01)
    step = nice_ceil(x / 5.0)
    return math.ceil(x / step - 1e-9) * step


def to_rgb(cmap, values, vmax):
    v = np.clip(np.asarray(values, dtype=float) / vmax, 0.0, 1.0)
    return (cmap(v)[..., :3] * 255 + 0.5).astype(np.uint8)
