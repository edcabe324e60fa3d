"""Read back what ``apply`` wrote: the lattice layer's meshes and the source of a result.

Used by ``usdlattice render`` on a ``STEM.deformed.usda``.
"""
from __future__ import annotations

import numpy as np

from .write import MARKER


def source_of(stage):
    """Path of the source stage a ``STEM.deformed.usda`` sublayers, or None for any other stage."""
    from pxr import Sdf

    root = stage.GetRootLayer()
    if MARKER not in (root.customLayerData or {}) or not root.subLayerPaths:
        return None
    layer = Sdf.Layer.FindOrOpenRelativeToLayer(root, root.subLayerPaths[-1])
    return layer.realPath if layer is not None else None


def applied_settings(stage, skel_path) -> dict | None:
    """The effective settings ``apply`` recorded for ``skel_path`` in the layers of a
    result stage (``cell_size_m``, ``body_radius_m``, ...), or None where no layer of
    the stage's layer stack is ``apply``'s or it did not deform that skeleton."""
    import json

    for layer in stage.GetLayerStack(includeSessionLayers=False):
        mine = (layer.customLayerData or {}).get(MARKER)
        if not isinstance(mine, dict) or "settings" not in mine:
            continue
        try:
            found = json.loads(mine["settings"]).get(str(skel_path))
        except (TypeError, ValueError, AttributeError):
            continue
        if isinstance(found, dict):
            return found
    return None


def _lattice_scope(stage, skel_path):
    """The ``/UsdLattice/<name>`` scope ``apply`` wrote for ``skel_path``, or None.

    Skeletons with the same name (``/A/Skel``, ``/B/Skel``) get ``Skel``, ``Skel_2``, ...;
    each scope's documentation names its skeleton (found by tests/test_cli_render.py)."""
    from pxr import Sdf

    root = stage.GetPrimAtPath("/UsdLattice")
    if not root:
        return None
    doc = f"usdlattice lattices for {skel_path}"
    for child in root.GetChildren():
        if child.GetMetadata("documentation") == doc:
            return child
    base = root.GetChild(Sdf.Path(skel_path).name)
    documented = base.GetMetadata("documentation") if base else None
    if not base or (documented and documented.startswith("usdlattice lattices for ")):
        return None  # absent, or another skeleton's
    return base


def read_lattice(stage, mpu, skel_path):
    """Rest/deformed lattice, constraints and pins written by ``apply``, or None."""
    from pxr import UsdGeom

    base = _lattice_scope(stage, skel_path)
    if not base:
        return None
    groups = [base] if base.GetChild("Rest") else [c for c in base.GetChildren() if c.GetChild("Rest")]
    if not groups:
        return None
    g = groups[0]
    rest = np.array(UsdGeom.Mesh(g.GetChild("Rest")).GetPointsAttr().Get(), float) * mpu
    deformed = np.array(UsdGeom.Mesh(g.GetChild("Deformed")).GetPointsAttr().Get(), float) * mpu
    cons = g.GetChild("Constraints")
    seg = np.array(UsdGeom.BasisCurves(cons).GetPointsAttr().Get() or [], float).reshape(-1, 2, 3) * mpu \
        if cons else np.zeros((0, 2, 3))
    pins = g.GetChild("Pinned")
    pinned = np.array(UsdGeom.Points(pins).GetPointsAttr().Get() or [], float).reshape(-1, 3) * mpu \
        if pins else np.zeros((0, 3))
    lo = rest.min(0)
    h = float(np.min(np.diff(np.unique(np.round(rest[:, 0], 6))))) if len(rest) > 1 else 1.0
    shape = tuple(int(round((rest[:, a].max() - lo[a]) / h)) + 1 for a in range(3))
    return rest, deformed, seg, pinned, shape
